extends Node
# HTTP client for the iik pose service, a Node: add it to the scene tree, call solve() (or
# solve_batch, candidates, refine, models, model_detail), and receive the answer with the
# signal answered(id, result, error): result is the answer's JSON (a Solution dictionary for
# solve) and error null, or result null and error {"status", "code", "message"}.
#
#   var iik = preload("res://addons/iik/iik_client.gd").new()
#   add_child(iik)
#   iik.base_url = "http://127.0.0.1:8000"
#   iik.connect("answered", self, "_on_answer")
#   var id = iik.solve("cmu/right_leg", space.to_limb(target), {"refine": true, "limb_length": 0.92})
#
# Targets may be Vector3 (32-bit floats in Godot 3) or [x, y, z] arrays (64-bit). Each request
# uses its own HTTPRequest child, so requests run concurrently and answer in any order: match by id.
# Godot 4: request(url, headers, method, body) lost the ssl argument; the signal is the same.

signal answered(id, result, error)

const Json = preload("res://addons/iik/iik_json.gd")

var base_url := "http://127.0.0.1:8000"
var timeout_seconds := 30.0
var _next_id := 0


func solve(model: String, target, options: Dictionary = {}) -> int:
	var body = options.duplicate()
	body["target"] = target
	return _post(model, "/solve", body)


# options may hold "orientations" and "hints" (one per target), "sequence": true, "limb_length".
func solve_batch(model: String, targets: Array, options: Dictionary = {}) -> int:
	var body = options.duplicate()
	body["targets"] = targets
	return _post(model, "/solve/batch", body)


func candidates(model: String, target, max_candidates: int = 8, options: Dictionary = {}) -> int:
	var body = options.duplicate()
	body["target"] = target
	body["max_candidates"] = max_candidates
	return _post(model, "/candidates", body)


func refine(model: String, target, dofs: Array, options: Dictionary = {}) -> int:
	var body = options.duplicate()
	body["target"] = target
	body["dofs"] = dofs
	return _post(model, "/refine", body)


func models() -> int:
	return _send("/v1/models", HTTPClient.METHOD_GET, "")


# The model detail: joints, channels, DOF ranges, limb length, training.
func model_detail(model: String) -> int:
	var path = model_path(model)
	if path == "":
		return _refuse("model id must be SKELETON/LIMB (e.g. cmu/right_leg), got '%s'" % model)
	return _send(path, HTTPClient.METHOD_GET, "")


# What limb space is for the model: origin, frame, rest positions, units and axes of its data
# (LimbSpace.axes_from_space() turns the answer into model axes).
func model_space(model: String) -> int:
	var path = model_path(model)
	if path == "":
		return _refuse("model id must be SKELETON/LIMB (e.g. cmu/right_leg), got '%s'" % model)
	return _send(path + "/space", HTTPClient.METHOD_GET, "")


static func model_path(model: String) -> String:
	var parts = model.split("/")
	if parts.size() != 2 or parts[0] == "" or parts[1] == "":
		return ""
	return "/v1/models/%s/%s" % [parts[0].http_escape(), parts[1].http_escape()]


func _post(model: String, suffix: String, body: Dictionary) -> int:
	var path = model_path(model)
	if path == "":
		return _refuse("model id must be SKELETON/LIMB (e.g. cmu/right_leg), got '%s'" % model)
	return _send(path + suffix, HTTPClient.METHOD_POST, Json.write(body))


func _send(path: String, method: int, body: String) -> int:
	_next_id += 1
	var id = _next_id
	if not (base_url.begins_with("http://") or base_url.begins_with("https://")):
		call_deferred("_answer", id, null, {"status": null, "code": "invalid_url",
			"message": "base_url must start with http:// or https:// (e.g. http://127.0.0.1:8000), got '%s'" % base_url})
		return id
	var request = HTTPRequest.new()
	request.timeout = timeout_seconds
	add_child(request)
	request.connect("request_completed", self, "_completed", [id, request])
	var headers = ["Content-Type: application/json"] if body != "" else []
	var err = request.request(base_url.rstrip("/") + path, PoolStringArray(headers), true, method, body)
	if err != OK:
		request.queue_free()
		call_deferred("_answer", id, null, {"status": null, "code": "connection_error", "message": "cannot send to %s (error %d)" % [base_url, err]})
	return id


func _refuse(message: String) -> int:
	_next_id += 1
	call_deferred("_answer", _next_id, null, {"status": null, "code": "invalid_request", "message": message})
	return _next_id


func _completed(result: int, status: int, _headers, body: PoolByteArray, id: int, request: HTTPRequest) -> void:
	request.queue_free()
	if result != HTTPRequest.RESULT_SUCCESS:
		_answer(id, null, {"status": null, "code": "connection_error", "message": "cannot reach %s (HTTPRequest result %d)" % [base_url, result]})
		return
	var parsed = Json.parse(body.get_string_from_utf8())
	if not parsed["ok"]:
		_answer(id, null, {"status": status, "code": "invalid_answer", "message": parsed["message"]})
	elif status >= 400:
		var error = parsed["value"].get("error", {}) if typeof(parsed["value"]) == TYPE_DICTIONARY else {}
		_answer(id, null, {"status": status, "code": error.get("code", "http_error"), "message": error.get("message", "HTTP %d" % status)})
	else:
		_answer(id, parsed["value"], null)


func _answer(id: int, result, error) -> void:
	emit_signal("answered", id, result, error)
