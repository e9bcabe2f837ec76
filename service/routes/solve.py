"""The compute routes: solve, solve/batch, candidates, refine.

Each answers with the core's dicts encoded directly (no response-model validation) and a
``Server-Timing: solve;dur=<ms>`` header covering the computation and the assembly of the
answer's dicts. What each body may hold (6-DOF targets, hints, ``previous``, ``sequence``,
``limb_length``) is in :mod:`..schemas`; the work in :mod:`..compute`.

Most valid solve, candidates and refine bodies never reach these routes: the lane
(:mod:`..lane`) answers them before routing, with the same compute functions and the same
bytes, headers and metrics. What it leaves (every error, heavy work, anything unusual) is
answered here.
"""
from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response

from .. import columns, compute, metrics
from ..deps import BatchCall, CandidatesCall, RefineCall, SolveCall
from ..schemas import (
    BatchRequest, BatchSolutions, Candidates, CandidatesRequest, RefineRequest, Solution, SolveRequest,
    error_responses, request_body_doc,
)

router = APIRouter(prefix="/v1/models/{skeleton}/{limb}", tags=["solve"])
_ERRORS = error_responses(404, 413, 415, 422)


def timed_json(body: bytes, seconds: float) -> Response:
    return Response(body, media_type="application/json",
                    headers={"Server-Timing": f"solve;dur={seconds * 1000:.3f}"})


@router.post("/solve", response_model=Solution, responses=_ERRORS, openapi_extra=request_body_doc(SolveRequest),
             summary="The natural posture reaching a target",
             description="With `orientation` a 6-DOF target, with `hint` a pole target for the knee or elbow, "
                         "with `previous` (your last answer's dofs) a tracked answer moving smoothly from it, "
                         "with `limb_length` in your character's units. A target far outside the limb's reach "
                         "gets a `warnings` entry.")
async def solve(call: SolveCall) -> Response:
    body, seconds = await compute.run(compute.solve, call)
    metrics.answered("solve", call.entry.id, seconds)
    return timed_json(body, seconds)


@router.post("/solve/batch", response_model=BatchSolutions, responses={**_ERRORS, 200: {"content": {columns.NPY: {}}}},
             openapi_extra=request_body_doc(BatchRequest), summary="Many targets, answers in order",
             description="`sequence: true` answers the targets as consecutive frames of one motion (one track); "
                         "`orientations` and `hints` hold one entry (or null) per target; `fields` keeps only "
                         "those fields of each Solution. With `Accept: application/x-npy` the answer is one NumPy "
                         "structured array (`.npy`), one row per target, one column per field.")
async def solve_batch(call: BatchCall) -> Response:
    npy = columns.wants_npy(call.request.headers.get("accept"))
    body, seconds = await compute.run(compute.solve_batch, call, "npy" if npy else "json")
    metrics.answered("solve/batch", call.entry.id, seconds)
    if npy:
        return Response(body, media_type=columns.NPY, headers={"Server-Timing": f"solve;dur={seconds * 1000:.3f}"})
    return timed_json(body, seconds)


@router.post("/candidates", response_model=Candidates, responses=_ERRORS,
             openapi_extra=request_body_doc(CandidatesRequest), summary="Distinct postures reaching a target")
async def candidates(call: CandidatesCall) -> Response:
    body, seconds = await compute.run(compute.candidates, call)
    metrics.answered("candidates", call.entry.id, seconds)
    return timed_json(body, seconds)


@router.post("/refine", response_model=Solution, responses=_ERRORS, openapi_extra=request_body_doc(RefineRequest),
             summary="Refine a given posture onto a target")
async def refine(call: RefineCall) -> Response:
    body, seconds = await compute.run(compute.refine, call)
    metrics.answered("refine", call.entry.id, seconds)
    return timed_json(body, seconds)
