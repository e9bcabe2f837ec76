extends Node
# The WebSocket stream /v1/stream, a Node: poll()ed in _process. Requests go out at once; each
# answer arrives with the signal answered(id, result, error) (as iik_client.gd). Tracks keep a
# limb's answers continuous from frame to frame (the server starts each from the track's last
# answer, "tracked": true); reset a track after a cut or a teleport.
#
#   var stream = preload("res://addons/iik/iik_stream.gd").new()
#   add_child(stream)
#   stream.connect("answered", self, "_on_answer")
#   stream.open("http://127.0.0.1:8000")              # signal opened() when ready
#   var foot = stream.track("cmu/left_leg", "left_foot")
#   foot.solve(space.to_limb(target))                  # every frame; returns the request id
#
# Godot 4: WebSocketPeer replaces WebSocketClient (connect_to_url, poll, get_ready_state,
# send_text, get_packet); the rest of this file stays.

signal opened()
signal closed(reason)
signal answered(id, result, error)

const Json = preload("res://addons/iik/iik_json.gd")
const Track = preload("res://addons/iik/iik_track.gd")

var _socket := WebSocketClient.new()
var _open := false
var _next_id := 0
var _queue := []  # messages written before the connection was open


func _init() -> void:
	_socket.connect("connection_established", self, "_on_established")
	_socket.connect("connection_closed", self, "_on_closed")
	_socket.connect("connection_error", self, "_on_error")
	_socket.connect("data_received", self, "_on_data")


# base_url: the service's http:// URL; the stream is ws://host:port/v1/stream.
func open(base_url: String) -> int:
	if not (base_url.begins_with("http://") or base_url.begins_with("https://")):
		push_error("iik: base URL must start with http:// or https://, got '%s'" % base_url)
		return ERR_INVALID_PARAMETER
	var ws_url = "ws" + base_url.rstrip("/").substr(4) + "/v1/stream"
	return _socket.connect_to_url(ws_url)


func close() -> void:
	_socket.disconnect_from_host()


func is_open() -> bool:
	return _open


func _process(_delta: float) -> void:
	poll()


func poll() -> void:
	_socket.poll()


# fields: the HTTP body's fields ("refine", "orientation", "hint", "limb_length", ...).
func solve(model: String, target, fields: Dictionary = {}, track_name: String = "", reset: bool = false) -> int:
	var request = fields.duplicate()
	request["op"] = "solve"
	request["model"] = model
	request["target"] = target
	if track_name != "":
		request["track"] = track_name
	if reset:
		request["reset"] = true
	return send(request)


func candidates(model: String, target, max_candidates: int = 8, fields: Dictionary = {}) -> int:
	var request = fields.duplicate()
	request["op"] = "candidates"
	request["model"] = model
	request["target"] = target
	request["max_candidates"] = max_candidates
	return send(request)


func refine(model: String, target, dofs: Array, fields: Dictionary = {}) -> int:
	var request = fields.duplicate()
	request["op"] = "refine"
	request["model"] = model
	request["target"] = target
	request["dofs"] = dofs
	return send(request)


# One request {"op", "model", ...}: its id is set here and returned.
func send(request: Dictionary) -> int:
	_next_id += 1
	request["id"] = _next_id
	_write(Json.write(request))
	return _next_id


# Several requests in one message (the four limbs of a VR frame): their ids, in order.
func send_many(requests: Array) -> Array:
	var ids = []
	for request in requests:
		_next_id += 1
		request["id"] = _next_id
		ids.append(_next_id)
	_write(Json.write(requests))
	return ids


# A named track of one model on this connection.
func track(model: String, name: String):
	return Track.new(self, model, name)


func _write(text: String) -> void:
	if not _open:
		_queue.append(text)
		return
	_socket.get_peer(1).put_packet(text.to_utf8())


func _on_established(_protocol: String) -> void:
	_open = true
	_socket.get_peer(1).set_write_mode(WebSocketPeer.WRITE_MODE_TEXT)
	for text in _queue:
		_socket.get_peer(1).put_packet(text.to_utf8())
	_queue.clear()
	emit_signal("opened")


func _on_closed(_clean: bool) -> void:
	_open = false
	emit_signal("closed", "the stream is closed")


func _on_error() -> void:
	_open = false
	emit_signal("closed", "cannot connect to the stream")


func _on_data() -> void:
	var parsed = Json.parse(_socket.get_peer(1).get_packet().get_string_from_utf8())
	if not parsed["ok"]:
		push_error("iik: the server's answer is not JSON: %s" % parsed["message"])
		return
	var answers = parsed["value"] if typeof(parsed["value"]) == TYPE_ARRAY else [parsed["value"]]
	for answer in answers:
		var id = answer.get("id")
		if typeof(id) == TYPE_REAL:
			id = int(id)  # JSON numbers come back as floats
		if answer.has("error"):
			emit_signal("answered", id, null, answer["error"])
		else:
			emit_signal("answered", id, answer.get("result"), null)
