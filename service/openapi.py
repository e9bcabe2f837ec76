"""The OpenAPI document, made to say exactly what the server accepts.

FastAPI derives it from the schemas; what depends on the loaded models is
added here, once, when the document is first asked for:

- a posture (``dofs``, ``previous``) has one number per DOF of the model, which the generic
  ``/v1/models/{skeleton}/{limb}/...`` routes cannot state: there it is bounded by the fewest
  and most DOF of the loaded models, and each loaded model gets its own copy of the compute
  operations (tag "per model"), whose postures have exactly its DOF count and whose examples
  fit it. Those copies are the same routes, documented precisely.
"""
from __future__ import annotations

import copy

from fastapi import FastAPI

from .registry import ModelRegistry

GENERIC = "/v1/models/{skeleton}/{limb}/"
COMPUTE = ("solve", "solve/batch", "candidates", "refine")
POSTURES = ("dofs", "previous")


def install(app: FastAPI, registry: ModelRegistry) -> None:
    generate = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            document = generate()  # FastAPI's, kept in app.openapi_schema
            _complete(document, registry)
        return app.openapi_schema

    app.openapi = openapi


def _complete(document: dict, registry: ModelRegistry) -> None:
    paths = document["paths"]
    dofs = sorted({entry.dof for entry in registry.entries.values()})
    per_model = {}
    for route in COMPUTE:
        operation = paths.get(GENERIC + route, {}).get("post")
        if operation is None:
            continue
        schema = _body_schema(operation)
        for entry in registry.entries.values():
            copied = _for_model(operation, route, entry.id, entry.dof)
            per_model[f"/v1/models/{entry.id}/{route}"] = {"post": copied}
        if dofs and _has_postures(schema):
            _bound_postures(schema, dofs[0], dofs[-1])
            # The generic route's example model would pair its DOF count with every posture
            # length between the fewest and the most: the per-model copies carry the examples.
            for parameter in operation.get("parameters", []):
                parameter.pop("example", None)
    paths.update(per_model)


def _body_schema(operation: dict) -> dict:
    return operation["requestBody"]["content"]["application/json"]["schema"]


def _has_postures(schema: dict) -> bool:
    return any(name in schema["properties"] for name in POSTURES)


def _bound_postures(schema: dict, fewest: int, most: int) -> None:
    for name in POSTURES:
        field = schema["properties"].get(name)
        if field is not None:
            for form in field.get("anyOf", [field]):
                if form.get("type") == "array":
                    form["minItems"], form["maxItems"] = fewest, most


def _for_model(operation: dict, route: str, model_id: str, dof: int) -> dict:
    """The generic operation for one model: no path parameters, postures of ``dof`` numbers."""
    copied = copy.deepcopy(operation)
    copied.pop("parameters", None)
    copied["tags"] = ["per model"]
    copied["summary"] = f"{operation.get('summary', route)} ({model_id}, {dof} DOF)"
    copied["operationId"] = f"{operation['operationId']}__{model_id.replace('/', '__')}"
    copied["responses"].pop("404", None)
    schema = _body_schema(copied)
    _bound_postures(schema, dof, dof)
    posture = [0.0] * dof
    for name in POSTURES:
        field = schema["properties"].get(name)
        if field is not None and "examples" in field:
            field["examples"] = [posture]
    for example in schema.get("examples", []):
        for name in POSTURES:
            if name in example:
                example[name] = posture
    return copied
