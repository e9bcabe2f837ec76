extends Reference
# One limb followed over time on a stream (see iik_stream.gd's track()).

var stream
var model: String
var name: String
# Only these Solution fields in each frame's answer, e.g. ["dofs"] (about 200 bytes a leg
# instead of 1.5 kB); empty (the default): all. The track moves on from its full answers either way.
var answer_fields := []
var _reset_next := false


func _init(owner_stream, model_id: String, track_name: String) -> void:
	stream = owner_stream
	model = model_id
	name = track_name


# The next frame starts afresh (after a cut, a teleport, a respawn).
func reset() -> void:
	_reset_next = true


# This frame's target; returns the request id (the answer comes with the stream's answered signal).
func solve(target, fields: Dictionary = {}) -> int:
	var reset = _reset_next
	_reset_next = false
	return stream.solve(model, target, _with_answer_fields(fields), name, reset)


# This frame as one request of stream.send_many() (all limbs of a frame in one message).
func request(target, fields: Dictionary = {}) -> Dictionary:
	var out = _with_answer_fields(fields)
	out["op"] = "solve"
	out["model"] = model
	out["target"] = target
	out["track"] = name
	if _reset_next:
		out["reset"] = true
		_reset_next = false
	return out


func _with_answer_fields(fields: Dictionary) -> Dictionary:
	var out = fields.duplicate()
	if not answer_fields.empty() and not out.has("fields"):
		out["fields"] = answer_fields.duplicate()
	return out
