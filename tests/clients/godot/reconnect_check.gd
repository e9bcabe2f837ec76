extends SceneTree
# The reconnect tests' rig (tests/clients/rigs.py) played by the Godot addon: two tracks, one
# frame in flight per track, through a relay in front of a replica the test kills or restarts.
# Prints one JSON line per answer, reconnect and failure.

const Json = preload("res://addons/iik/iik_json.gd")
const Stream = preload("res://addons/iik/iik_stream.gd")

var plan: Dictionary
var stream
var track_of := {}  # request id -> track name
var elapsed := 0.0


func _initialize() -> void:
	var f = File.new()
	if f.open(OS.get_environment("IIK_PLAN"), File.READ) != OK:
		printerr("ReconnectCheck: cannot read the plan file")
		quit(1)
		return
	plan = Json.parse(f.get_as_text())["value"]
	f.close()
	stream = Stream.new()
	stream.api_key = plan["api_key"]
	stream.reconnect = plan["reconnect"]
	stream.give_up_after = plan["give_up_after"] if plan["give_up_after"] != null else 0.0
	if plan["answer_timeout"] != null:
		stream.answer_timeout = plan["answer_timeout"]
	root.add_child(stream)
	stream.connect("reconnected", self, "_on_reconnected")
	stream.connect("closed", self, "_on_closed")
	run()


func _idle(delta: float) -> bool:
	elapsed += delta
	if elapsed > 600.0:  # a safety net: never hang the test suite
		printerr("ReconnectCheck: timed out")
		quit(1)
	return false


func emit(kind: String, fields: Dictionary) -> void:
	fields["kind"] = kind
	print(Json.write(fields))


func _on_reconnected(attempts: int, close_code: int, resent_ids: Array) -> void:
	emit("reconnected", {"attempts": attempts, "code": close_code if close_code != -1 else null, "resent": resent_ids})


func _on_closed(reason: String) -> void:
	emit("closed", {"reason": reason})


func run() -> void:
	stream.open(plan["url"])
	yield(stream, "opened")
	var tracks = []
	for name in plan["tracks"]:
		tracks.append(stream.track(plan["model"], name))
	var path = plan["path"]
	var failure = null
	for frame in range(int(plan["frames"])):
		var waiting = {}
		for track in tracks:
			var id = track.solve(path[frame % path.size()])
			track_of[id] = track.name
			waiting[id] = true
		while not waiting.empty():
			var args = yield(stream, "answered")
			var id = args[0]
			if not waiting.has(id):
				continue
			waiting.erase(id)
			if args[2] != null:
				emit("answer", {"id": id, "error": args[2]})
				failure = args[2]
			else:
				emit("answer", {"id": id, "track": track_of[id], "tracked": args[1].get("tracked", false)})
		if failure != null:
			emit("failed", {"code": failure["code"], "message": failure["message"]})
			break
	emit("done", {})
	stream.close()
	quit(0)
