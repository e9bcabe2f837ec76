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
# options are the HTTP body's fields. "limits": LIMITS_SOFT (the server's default: a target the
# limb can reach is met, a joint leaving its learned region as little as it must; the answer's
# "limit_excess_deg" says how far) or LIMITS_STRICT (the answer stays inside the regions and is
# "reachable": false where they do not reach). Any other value is answered as an error
# {"code": "invalid_request"} without sending anything.
#
# Targets may be Vector3 (32-bit floats in Godot 3) or [x, y, z] arrays (64-bit). Each request
# uses its own HTTPRequest child, so requests run concurrently and answer in any order: match by id.
#
# api_key is sent as "Authorization: Bearer <key>". Every request is idempotent, so one that
# meets a connection error, or a 503 (a draining server, a load balancer without a ready one),
# is sent once more (after its Retry-After when that is at most RETRY_AFTER_MAX seconds; a longer
# one, and a 503 deadline_exceeded, are answered as errors at once); retry = false switches it off.
# Godot 4: request(url, headers, method, body) lost the ssl argument; the signal is the same.

signal answered(id, result, error)

const Json = preload("res://addons/iik/iik_json.gd")

var base_url := "http://127.0.0.1:8000"
var timeout_seconds := 30.0
var api_key := ""
var retry := true

const LIMITS_SOFT = "soft"
const LIMITS_STRICT = "strict"
const RETRY_AFTER_MAX = 2.0  # seconds
const RETRY_PAUSE = 0.05  # seconds before the retry when the server named no wait
# HTTPRequest results that mean the connection failed or dropped (a timeout is not retried: it would double the wait).
const RETRYABLE_RESULTS = [HTTPRequest.RESULT_CANT_CONNECT, HTTPRequest.RESULT_CONNECTION_ERROR, HTTPRequest.RESULT_NO_RESPONSE]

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


# Why the request's "limits" cannot be sent ("" when it is absent, "soft" or "strict"): a typo
# is said at once, with the value, rather than as the server's 422.
static func limits_problem(fields: Dictionary) -> String:
	if not fields.has("limits") or fields["limits"] in [LIMITS_SOFT, LIMITS_STRICT]:
		return ""
	return "limits must be \"soft\" or \"strict\" (or left out for the server's default, \"soft\"), got %s" % Json.write(fields["limits"])


static func model_path(model: String) -> String:
	var parts = model.split("/")
	if parts.size() != 2 or parts[0] == "" or parts[1] == "":
		return ""
	return "/v1/models/%s/%s" % [parts[0].http_escape(), parts[1].http_escape()]


func _post(model: String, suffix: String, body: Dictionary) -> int:
	var path = model_path(model)
	if path == "":
		return _refuse("model id must be SKELETON/LIMB (e.g. cmu/right_leg), got '%s'" % model)
	var problem = limits_problem(body)
	if problem != "":
		return _refuse(problem)
	return _send(path + suffix, HTTPClient.METHOD_POST, Json.write(body))


func _send(path: String, method: int, body: String) -> int:
	_next_id += 1
	var id = _next_id
	if not (base_url.begins_with("http://") or base_url.begins_with("https://")):
		call_deferred("_answer", id, null, {"status": null, "code": "invalid_url",
			"message": "base_url must start with http:// or https:// (e.g. http://127.0.0.1:8000), got '%s'" % base_url})
		return id
	if api_key != "" and (api_key.strip_edges() != api_key or api_key.find("\n") != -1 or api_key.find("\r") != -1):
		call_deferred("_answer", id, null, {"status": null, "code": "invalid_request",
			"message": "api_key must not hold line breaks or surrounding spaces"})
		return id
	_attempt(id, path, method, body, not retry)
	return id


# last: no retry is left for this request.
func _attempt(id: int, path: String, method: int, body: String, last: bool) -> void:
	var request = HTTPRequest.new()
	request.timeout = timeout_seconds
	add_child(request)
	request.connect("request_completed", self, "_completed", [id, request, [path, method, body, last]])
	var headers = ["Content-Type: application/json"] if body != "" else []
	if api_key != "":
		headers.append("Authorization: Bearer " + api_key)
	var err = request.request(base_url.rstrip("/") + path, PoolStringArray(headers), true, method, body)
	if err != OK:
		request.queue_free()
		call_deferred("_answer", id, null, {"status": null, "code": "connection_error", "message": "cannot send to %s (error %d)" % [base_url, err]})


func _refuse(message: String) -> int:
	_next_id += 1
	call_deferred("_answer", _next_id, null, {"status": null, "code": "invalid_request", "message": message})
	return _next_id


func _completed(result: int, status: int, headers: PoolStringArray, body: PoolByteArray, id: int, request: HTTPRequest, sent: Array) -> void:
	request.queue_free()
	var last = sent[3]
	if result != HTTPRequest.RESULT_SUCCESS:
		if not last and result in RETRYABLE_RESULTS:
			_retry_later(id, sent, RETRY_PAUSE)
			return
		_answer(id, null, {"status": null, "code": "connection_error", "message": "cannot reach %s (HTTPRequest result %d)" % [base_url, result]})
		return
	var parsed = Json.parse(body.get_string_from_utf8())
	if not last and status == 503:
		var wait = _retry_wait(headers, parsed)
		if wait >= 0.0:
			_retry_later(id, sent, wait)
			return
	if status >= 400:
		# A refusal from something other than the service (a load balancer) may not be JSON.
		var error = {}
		if parsed["ok"] and typeof(parsed["value"]) == TYPE_DICTIONARY and typeof(parsed["value"].get("error")) == TYPE_DICTIONARY:
			error = parsed["value"]["error"]
		_answer(id, null, {"status": status, "code": error.get("code", "http_error"), "message": error.get("message", "HTTP %d" % status)})
	elif not parsed["ok"]:
		_answer(id, null, {"status": status, "code": "invalid_answer", "message": parsed["message"]})
	else:
		_answer(id, parsed["value"], null)


func _answer(id: int, result, error) -> void:
	emit_signal("answered", id, result, error)


# Seconds to wait before sending the request again after a 503, or -1 not to.
static func _retry_wait(headers: PoolStringArray, parsed: Dictionary) -> float:
	if parsed["ok"] and typeof(parsed["value"]) == TYPE_DICTIONARY:
		var error = parsed["value"].get("error")
		if typeof(error) == TYPE_DICTIONARY and error.get("code") == "deadline_exceeded":
			return -1.0  # the computation itself is too long: the same request would run out again
	for header in headers:
		if header.to_lower().begins_with("retry-after:"):
			var value = header.substr(len("retry-after:")).strip_edges()
			if not value.is_valid_float():
				return RETRY_PAUSE  # an HTTP date: not worth parsing for a wait of at most two seconds
			var wait = float(value)
			return -1.0 if wait > RETRY_AFTER_MAX else max(0.0, wait)
	return RETRY_PAUSE


func _retry_later(id: int, sent: Array, wait: float) -> void:
	var timer = get_tree().create_timer(wait)
	timer.connect("timeout", self, "_attempt", [id, sent[0], sent[1], sent[2], true])
