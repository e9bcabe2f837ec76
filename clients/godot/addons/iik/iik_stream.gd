extends Node
# The WebSocket stream /v1/stream, a Node: poll()ed in _process. Requests go out at once; each
# answer arrives with the signal answered(id, result, error) (as iik_client.gd). Tracks keep a
# limb's answers continuous from frame to frame (the server starts each from the track's last
# answer, "tracked": true); reset a track after a cut or a teleport.
#
#   var stream = preload("res://addons/iik/iik_stream.gd").new()
#   add_child(stream)
#   stream.connect("answered", self, "_on_answer")
#   stream.api_key = "..."                             # optional: Authorization: Bearer <key>
#   stream.open("http://127.0.0.1:8000")              # signal opened() when ready
#   var foot = stream.track("cmu/left_leg", "left_foot")
#   foot.answer_fields = ["dofs"]                      # optional: compact answers, the dofs only
#   foot.solve(space.to_limb(target))                  # every frame; returns the request id
#   foot.solve(space.to_limb(target), {"limits": "strict"})   # inside the captured ranges only
#
# A request whose "limits" is neither "soft" nor "strict" is not sent: it is answered with the
# error {"code": "invalid_request"} naming the value (see iik_client.gd's limits_problem).
#
# A lost connection (the server restarted, closing with 1012, or it went away) is reconnected
# with capped exponential backoff and jitter: every request sent and not answered is sent again
# with its id, and each track's next frame goes out with "reset": true (the track starts afresh
# on the new connection); then the signal reconnected(attempts, close_code, resent_ids), where
# close_code is the lost connection's (1012: the server restarted; -1: it dropped). With reconnect =
# false, or after give_up_after seconds without a connection, each unanswered request is
# answered with the error {"code": "connection_lost"} and the signal closed(reason) ends the stream.
#
# Godot 4: WebSocketPeer replaces WebSocketClient (connect_to_url, poll, get_ready_state,
# send_text, get_packet); the rest of this file stays.

signal opened()
signal reconnected(attempts, close_code, resent_ids)
signal closed(reason)
signal answered(id, result, error)

const Json = preload("res://addons/iik/iik_json.gd")
const Track = preload("res://addons/iik/iik_track.gd")
const Client = preload("res://addons/iik/iik_client.gd")

# Sent as "Authorization: Bearer <key>" with the upgrade request (each reconnect's too).
var api_key := ""
var reconnect := true
# Attempt n (from 0) waits a random time between half and all of min(max_delay, first_delay * 2^n).
var first_delay := 0.05
var max_delay := 2.0
# Seconds without a connection before giving up; 0 or less: never.
var give_up_after := 30.0
# Godot 3's WebSocketClient does not report a close that the server begins with a close
# handshake: it stays "connected" and nothing more arrives (nor does a connection cut without a
# FIN). So a connection on which a request has waited answer_timeout seconds with nothing at all
# arriving is taken as lost too, and reconnected. 0 or less: never. The server answers or
# refuses within its request deadline (10 s by default); only during a server's first warm-up
# may an answer take longer, and then the request is simply sent again.
var answer_timeout := 15.0

# Close codes that say a message itself was refused: sending it again would be refused again.
const FINAL_CLOSE_CODES = [1002, 1003, 1007, 1008, 1009, 1010]

enum {CLOSED, CONNECTING, OPEN, WAITING}

var _socket: WebSocketClient
var _url := ""
var _state := CLOSED
var _next_id := 0
var _unanswered := []  # messages sent (or waiting to be) and not answered yet, in order
var _tracks := {}  # "model\ntrack" of every track named on this stream
var _fresh := {}  # tracks whose next frame goes out with reset: true
var _ever_open := false
var _failed := false
var _end_code := "connection_lost"  # the error code of requests sent after the end: "closed" when closed here
var _attempts := 0
var _lost_at := 0
var _heard_at := 0  # when the current connection last brought anything (or a request was sent onto a quiet one)
var _retry_at := 0
var _rng := RandomNumberGenerator.new()  # its own: seeding it leaves the game's global one alone
var _close_code := -1  # the current connection's close code, once the server sent one
var _lost_code := -1  # the lost connection's, while reconnecting


func _init() -> void:
	_rng.randomize()  # rigs dropped together must not come back in step


# base_url: the service's http:// URL; the stream is ws://host:port/v1/stream.
func open(base_url: String) -> int:
	if not (base_url.begins_with("http://") or base_url.begins_with("https://")):
		push_error("iik: base URL must start with http:// or https://, got '%s'" % base_url)
		return ERR_INVALID_PARAMETER
	if api_key != "" and (api_key.strip_edges() != api_key or api_key.find("\n") != -1 or api_key.find("\r") != -1):
		push_error("iik: api_key must not hold line breaks or surrounding spaces")
		return ERR_INVALID_PARAMETER
	_url = "ws" + base_url.rstrip("/").substr(4) + "/v1/stream"
	_ever_open = false
	_failed = false
	_attempts = 0
	return _connect_now()


func close() -> void:
	var was = _state
	_state = CLOSED
	_failed = true
	_end_code = "closed"
	if was == OPEN or was == CONNECTING:
		_drop_socket()
	if was != CLOSED:
		emit_signal("closed", "the stream was closed")


func is_open() -> bool:
	return _state == OPEN


func _process(_delta: float) -> void:
	poll()


func poll() -> void:
	if _state == WAITING and OS.get_ticks_msec() >= _retry_at:
		_connect_now()
	if _state == CONNECTING or _state == OPEN:
		_socket.poll()
	if _state == OPEN and answer_timeout > 0.0 and not _unanswered.empty() \
			and OS.get_ticks_msec() - _heard_at > answer_timeout * 1000.0:
		_drop_socket()
		_lost("no answer for %s s" % answer_timeout)


# fields: the HTTP body's fields ("refine", "orientation", "hint", "limb_length", "limits", ...), and
# "fields": ["dofs", ...] for an answer holding only those Solution fields (a track's answer_fields).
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
	var problem = Client.limits_problem(request)
	if problem != "":
		call_deferred("_fail_one", request, problem, "invalid_request")
		return _next_id
	_note(request)
	_write(request)
	return _next_id


# Several requests in one message (the four limbs of a VR frame): their ids, in order.
func send_many(requests: Array) -> Array:
	var ids = []
	var problem = ""
	for request in requests:
		_next_id += 1
		request["id"] = _next_id
		ids.append(_next_id)
		if problem == "":
			problem = Client.limits_problem(request)
	if problem != "":
		# Not sent at all: a frame's limbs go together or not at all.
		call_deferred("_fail_one", requests, problem, "invalid_request")
		return ids
	for request in requests:
		_note(request)
	_write(requests)
	return ids


# A named track of one model on this connection.
func track(model: String, name: String):
	return Track.new(self, model, name)


# Remembers the tracks named, and puts reset on a track's first frame after a reconnect.
func _note(request: Dictionary) -> void:
	if not request.has("track"):
		return
	var key = "%s\n%s" % [request.get("model", ""), request["track"]]
	_tracks[key] = true
	if _fresh.has(key):
		_fresh.erase(key)
		request["reset"] = true


func _write(message) -> void:
	if _failed:
		# Answered on the next idle frame, once the caller holds the id it is given back.
		call_deferred("_fail_one", message, "the stream has ended", _end_code)
		return
	# Kept until answered: sent again after a reconnect (or once the first connection is open).
	if _unanswered.empty():
		_heard_at = OS.get_ticks_msec()  # the answer timeout counts from the oldest request waiting
	_unanswered.append(message)
	if _state == OPEN:
		_socket.get_peer(1).put_packet(Json.write(message).to_utf8())


# Closes the current connection without hearing from it again.
func _drop_socket() -> void:
	if _socket == null:
		return
	for signal_name in ["connection_established", "connection_closed", "connection_error", "server_close_request", "data_received"]:
		for c in _socket.get_signal_connection_list(signal_name):
			_socket.disconnect(signal_name, c["target"], c["method"])
	_socket.disconnect_from_host()


func _connect_now() -> int:
	_drop_socket()
	_socket = WebSocketClient.new()
	_socket.connect("connection_established", self, "_on_established")
	_socket.connect("connection_closed", self, "_on_closed")
	_socket.connect("connection_error", self, "_on_error")
	_socket.connect("server_close_request", self, "_on_close_request")
	_socket.connect("data_received", self, "_on_data")
	var headers = PoolStringArray()
	if api_key != "":
		headers.append("Authorization: Bearer " + api_key)
	_close_code = -1
	_attempts += 1
	_state = CONNECTING
	var err = _socket.connect_to_url(_url, PoolStringArray(), false, headers)
	if err != OK:
		call_deferred("_on_error")
	return err


func _on_established(_protocol: String) -> void:
	_socket.get_peer(1).set_write_mode(WebSocketPeer.WRITE_MODE_TEXT)
	var first = not _ever_open
	var attempts = _attempts
	_state = OPEN
	_ever_open = true
	_attempts = 0
	_heard_at = OS.get_ticks_msec()
	if not first:
		_fresh = _tracks.duplicate()
	var resent = []
	for message in _unanswered:
		for request in (message if typeof(message) == TYPE_ARRAY else [message]):
			if not first:
				_note(request)
				resent.append(request["id"])
		_socket.get_peer(1).put_packet(Json.write(message).to_utf8())
	if first:
		emit_signal("opened")
	else:
		emit_signal("reconnected", attempts, _lost_code, resent)


func _on_close_request(code: int, _reason: String) -> void:
	_close_code = code


func _on_closed(_clean: bool) -> void:
	_lost("the server closed the stream with code %d" % _close_code if _close_code != -1 else "the connection dropped")


func _on_error() -> void:
	_lost("cannot connect to %s" % _url)


func _lost(reason: String) -> void:
	if _state == CLOSED:
		return  # closed here: nothing to do
	if _state == OPEN:
		_lost_at = OS.get_ticks_msec()
		_lost_code = _close_code
	elif not _ever_open:
		# The first connection is not retried: a wrong URL or key is said at once.
		_fail(reason)
		return
	if not reconnect:
		_fail("%s; reconnect is off" % reason)
		return
	if _close_code in FINAL_CLOSE_CODES:
		_fail("%s; not reconnected: the server refused a message" % reason)
		return
	var ceiling = min(max_delay, first_delay * pow(2.0, min(_attempts, 60)))
	var wait = ceiling / 2.0 + _rng.randf() * ceiling / 2.0
	if give_up_after > 0.0 and OS.get_ticks_msec() + wait * 1000.0 - _lost_at > give_up_after * 1000.0:
		_fail("%s; no connection again within %s s" % [reason, give_up_after])
		return
	_state = WAITING
	_retry_at = OS.get_ticks_msec() + int(wait * 1000.0)


# The stream ends: every unanswered request is answered with connection_lost, then closed(reason).
func _fail(reason: String) -> void:
	_state = CLOSED
	_failed = true
	_end_code = "connection_lost"
	var messages = _unanswered
	_unanswered = []
	for message in messages:
		_fail_one(message, reason)
	emit_signal("closed", reason)


func _fail_one(message, reason: String, code: String = "connection_lost") -> void:
	for request in (message if typeof(message) == TYPE_ARRAY else [message]):
		emit_signal("answered", request["id"], null, {"status": null, "code": code,
			"message": "%s: %s" % [_url, reason]})


func _on_data() -> void:
	_heard_at = OS.get_ticks_msec()
	var peer = _socket.get_peer(1)
	while peer.get_available_packet_count() > 0:
		var parsed = Json.parse(peer.get_packet().get_string_from_utf8())
		if not _unanswered.empty():
			_unanswered.pop_front()  # the service answers a connection's messages in order, one answer each
		if not parsed["ok"]:
			push_error("iik: the server's answer is not JSON: %s" % parsed["message"])
			continue
		var answers = parsed["value"] if typeof(parsed["value"]) == TYPE_ARRAY else [parsed["value"]]
		for answer in answers:
			var id = answer.get("id")
			if typeof(id) == TYPE_REAL:
				id = int(id)  # JSON numbers come back as floats
			if answer.has("error"):
				emit_signal("answered", id, null, answer["error"])
			else:
				emit_signal("answered", id, answer.get("result"), null)
