extends SceneTree
# The addon's smallest complete use, runnable headless from the project's root:
#
#   godot3-server --no-window --path clients/godot -s res://example/follow_foot.gd
#
# against `iik serve` on http://127.0.0.1:8000 (IIK_URL says another; IIK_API_KEY, if set, is
# sent as the key). A character stands with its right hip at HIP, facing +Z, its leg 0.92 m long;
# its foot follows a small circle on the floor in front of it. One HTTP solve first, then the
# same leg as a track on the stream, frame by frame: each answer starts from the one before.
# In a game, the same calls go in a Node's _ready and _process (docs/engines.md, section 9).

const Client = preload("res://addons/iik/iik_client.gd")
const Stream = preload("res://addons/iik/iik_stream.gd")
const LimbSpace = preload("res://addons/iik/limb_space.gd")

const MODEL = "cmu/right_leg"
const HIP = Vector3(-0.1, 0.95, 0.0)  # the right hip, in world space (metres)
const LEG_LENGTH = 0.92  # hip to knee to ankle to toe, metres: answers come back in metres
const FRAMES = 12

var elapsed := 0.0


func _initialize() -> void:
	run()


func _idle(delta: float) -> bool:
	elapsed += delta
	if elapsed > 120.0:
		printerr("follow_foot: no answer after 120 s; is `iik serve` running?")
		quit(1)
	return false


# Where the foot should be at frame i: a circle of 5 cm on the floor, in front and to the right
# (the character's right is -X in Godot).
func foot_target(i: int) -> Vector3:
	var angle = TAU * i / FRAMES
	return Vector3(-(0.32 + 0.05 * cos(angle)), 0.13, 0.18 + 0.05 * sin(angle))


# The answer to request `id` from `node` (a client or a stream): [id, result, error].
func answer(node, id: int):
	while true:
		var args = yield(node, "answered")
		if args[0] == id:
			return args


func run() -> void:
	yield(self, "idle_frame")
	var url = OS.get_environment("IIK_URL")
	if url == "":
		url = "http://127.0.0.1:8000"
	var key = OS.get_environment("IIK_API_KEY")
	print("follow_foot: %s, %s" % [url, MODEL])
	# Limb space: the hip at the origin, the pelvis's axes (here the character stands upright).
	var space = LimbSpace.new(Basis(), HIP, LimbSpace.GODOT, LimbSpace.CMU)
	var options = {"limb_length": LEG_LENGTH, "refine": true}

	var client = Client.new()
	client.base_url = url
	client.api_key = key
	root.add_child(client)
	var got = yield(answer(client, client.solve(MODEL, space.to_limb(foot_target(0)), options)), "completed")
	if got[2] != null:
		printerr("follow_foot: %s: %s" % [got[2]["code"], got[2]["message"]])
		quit(1)
		return
	print("http solve: toe at %s, %.4f m from the target" % [space.to_world(got[1]["end_effector"]), got[1]["error"]])

	var stream = Stream.new()
	stream.api_key = key
	root.add_child(stream)
	stream.connect("reconnected", self, "_on_reconnected")
	stream.open(url)
	yield(stream, "opened")
	var foot = stream.track(MODEL, "right_foot")
	for i in range(FRAMES):
		got = yield(answer(stream, foot.solve(space.to_limb(foot_target(i)), {"limb_length": LEG_LENGTH})), "completed")
		if got[2] != null:
			printerr("follow_foot: %s: %s" % [got[2]["code"], got[2]["message"]])
			quit(1)
			return
		var knee = space.to_world(got[1]["positions"][1])
		print("frame %d: toe %.4f m from the target, knee at %s, tracked: %s" % [i, got[1]["error"], knee, got[1]["tracked"]])
	stream.close()
	print("follow_foot: done")
	quit(0)


func _on_reconnected(attempts: int, _close_code: int, _resent: Array) -> void:
	print("the stream came back after %d attempt(s)" % attempts)
