extends SceneTree
# The HTTP retry and API key cases (tests/clients/doors.py) played by the Godot addon: one solve
# per case, then one on a stream, each printed as a JSON line.

const Json = preload("res://addons/iik/iik_json.gd")
const Client = preload("res://addons/iik/iik_client.gd")
const Stream = preload("res://addons/iik/iik_stream.gd")

var plan: Dictionary
var elapsed := 0.0


func _initialize() -> void:
	var f = File.new()
	if f.open(OS.get_environment("IIK_PLAN"), File.READ) != OK:
		printerr("KeyCheck: cannot read the plan file")
		quit(1)
		return
	plan = Json.parse(f.get_as_text())["value"]
	f.close()
	run()


func _idle(delta: float) -> bool:
	elapsed += delta
	if elapsed > 300.0:  # a safety net: never hang the test suite
		printerr("KeyCheck: timed out")
		quit(1)
	return false


func emit(kind: String, fields: Dictionary) -> void:
	fields["kind"] = kind
	print(Json.write(fields))


func wait(node, id: int):
	while true:
		var args = yield(node, "answered")
		if args[0] == id:
			return args


func run() -> void:
	yield(self, "idle_frame")
	var client = Client.new()
	client.base_url = plan["url"]
	client.api_key = plan["api_key"]
	root.add_child(client)
	for case in plan["cases"]:
		client.retry = case["retry"]
		var args = yield(wait(client, client.solve(plan["model"], plan["target"])), "completed")
		if args[2] == null:
			emit("http", {"case": case["name"], "ok": true, "answer": args[1]})
		else:
			emit("http", {"case": case["name"], "ok": false, "status": args[2]["status"], "code": args[2]["code"]})
	var stream = Stream.new()
	stream.api_key = plan["api_key"]
	root.add_child(stream)
	stream.open(plan["url"])
	yield(stream, "opened")
	var answer = yield(wait(stream, stream.solve(plan["model"], plan["target"])), "completed")
	if answer[2] != null:
		printerr("KeyCheck: the stream's solve failed: %s" % answer[2])
		quit(1)
		return
	emit("stream", {"answer": answer[1]})
	stream.close()
	quit(0)
