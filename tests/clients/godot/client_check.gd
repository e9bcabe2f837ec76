extends SceneTree
# Drives the Godot addon against a running server as the plan (IIK_PLAN) says, and prints one
# JSON line per answer; tests/clients/test_godot.py compares them with the server's own answers.

const Json = preload("res://addons/iik/iik_json.gd")
const LimbSpace = preload("res://addons/iik/limb_space.gd")
const Client = preload("res://addons/iik/iik_client.gd")
const Stream = preload("res://addons/iik/iik_stream.gd")

var plan: Dictionary
var client
var stream
var failed := false
var elapsed := 0.0


func _initialize() -> void:
	var f = File.new()
	if f.open(OS.get_environment("IIK_PLAN"), File.READ) != OK:
		printerr("ClientCheck: cannot read the plan file")
		quit(1)
		return
	plan = Json.parse(f.get_as_text())["value"]
	f.close()
	client = Client.new()
	client.base_url = plan["url"]
	root.add_child(client)
	stream = Stream.new()
	root.add_child(stream)
	run()


func _idle(delta: float) -> bool:
	elapsed += delta
	if elapsed > 120.0:  # a safety net: never hang the test suite
		printerr("ClientCheck: timed out")
		quit(1)
	return false


func emit(kind: String, fields: Dictionary) -> void:
	fields["kind"] = kind
	print(Json.write(fields))


# Waits for the answer with this id: [id, result, error].
func wait(node, id: int):
	while true:
		var args = yield(node, "answered")
		if args[0] == id:
			return args


func answer_of(node, id: int):
	var args = yield(wait(node, id), "completed")
	if args[2] != null:
		printerr("ClientCheck: request %d failed: %s" % [id, args[2]])
		failed = true
	return args[1]


func run() -> void:
	yield(get_tree_idle(), "completed")
	var model = plan["model"]
	var targets = plan["targets"]
	for i in range(targets.size()):
		var s = yield(answer_of(client, client.solve(model, targets[i])), "completed")
		emit("http_solve", {"i": i, "answer": s})
		var r = yield(answer_of(client, client.solve(model, targets[i], {"refine": true})), "completed")
		emit("http_refine", {"i": i, "answer": r})
	var batch = yield(answer_of(client, client.solve_batch(model, targets)), "completed")
	emit("http_batch", {"answers": batch["solutions"]})
	var cands = yield(answer_of(client, client.candidates(model, targets[0], 4)), "completed")
	emit("http_candidates", {"answers": cands["candidates"]})
	var detail = yield(answer_of(client, client.model_detail(model)), "completed")
	emit("http_detail", {"answer": detail})
	var space = yield(answer_of(client, client.model_space(model)), "completed")
	var axes = LimbSpace.axes_from_space(space)
	emit("space", {"answer": space, "forward": axes.x, "up": axes.y, "right": axes.z})
	var unknown = yield(wait(client, client.solve("cmu/no_such_limb", targets[0])), "completed")
	emit("error", {"what": "unknown_model", "status": unknown[2]["status"], "code": unknown[2]["code"]})
	var bad = yield(wait(client, client.solve(model, targets[0], {"orientation": [1, 1, 1, 1]})), "completed")
	emit("error", {"what": "non_unit_orientation", "status": bad[2]["status"], "code": bad[2]["code"], "message": bad[2]["message"]})
	var oc = plan["orientation_case"]
	var o = yield(answer_of(client, client.solve(model, oc["target"], {"refine": true, "orientation": oc["orientation"]})), "completed")
	emit("http_orientation", {"answer": o})
	client.base_url = "localhost:8000"
	var no_scheme = yield(wait(client, client.solve(model, targets[0])), "completed")
	emit("error", {"what": "bad_url", "message": no_scheme[2]["message"]})
	client.base_url = plan["url"]

	stream.open(plan["url"])
	yield(stream, "opened")
	for i in range(targets.size()):
		var s = yield(answer_of(stream, stream.solve(model, targets[i])), "completed")
		emit("ws_solve", {"i": i, "answer": s})
	var requests = []
	for t in targets:
		requests.append({"op": "solve", "model": model, "target": t, "refine": true})
	var ids = stream.send_many(requests)
	var many = []
	for id in ids:
		many.append(yield(answer_of(stream, id), "completed"))
	emit("ws_many", {"answers": many})
	var ws_unknown = yield(wait(stream, stream.solve("cmu/no_such_limb", targets[0])), "completed")
	emit("error", {"what": "ws_unknown_model", "code": ws_unknown[2]["code"]})
	var track = stream.track(model, "check-track")
	var path = plan["track_path"]
	for i in range(path.size()):
		var s = yield(answer_of(stream, track.solve(path[i])), "completed")
		emit("ws_track", {"i": i, "answer": s})
	track.reset()
	var fresh = yield(answer_of(stream, track.solve(path[0])), "completed")
	emit("ws_track_reset", {"answer": fresh})
	# Compact answers: the same path on a new track with only the dofs, an array message with
	# three fields, and a field the server does not know.
	var compact = stream.track(model, "check-compact")
	compact.answer_fields = ["dofs"]
	for i in range(path.size()):
		var s = yield(answer_of(stream, compact.solve(path[i])), "completed")
		emit("ws_track_fields", {"i": i, "answer": s})
	var few = []
	for t in targets:
		few.append({"op": "solve", "model": model, "target": t, "refine": true, "fields": ["dofs", "error", "reachable"]})
	var few_answers = []
	for id in stream.send_many(few):
		few_answers.append(yield(answer_of(stream, id), "completed"))
	emit("ws_many_fields", {"answers": few_answers})
	var ws_field = yield(wait(stream, stream.solve(model, targets[0], {"fields": ["dofs", "pose"]})), "completed")
	emit("error", {"what": "ws_unknown_field", "code": ws_field[2]["code"], "message": ws_field[2]["message"]})
	yield(limits_check(), "completed")
	stream.close()

	for k in range(plan["conversions"].size()):
		conversion(k, plan["conversions"][k])
	aim_check()
	yield(skeleton_check(), "completed")
	quit(1 if failed else 0)


# "limits" over HTTP and on a track's frame, for a target only "soft" meets; a bad value is
# refused by the addon itself, over HTTP and on the stream.
func limits_check():
	var lc = plan["limits_case"]
	var model = lc["model"]
	for limits in [Client.LIMITS_STRICT, Client.LIMITS_SOFT]:
		var s = yield(answer_of(client, client.solve(model, lc["target"], {"refine": true, "limits": limits})), "completed")
		emit("http_limits", {"limits": limits, "answer": s})
		var t = yield(answer_of(stream, stream.track(model, "limits-" + limits).solve(lc["target"], {"limits": limits})), "completed")
		emit("ws_limits_track", {"limits": limits, "answer": t})
	var bad = yield(wait(client, client.solve(model, lc["target"], {"refine": true, "limits": "hard"})), "completed")
	emit("error", {"what": "bad_limits", "code": bad[2]["code"], "message": bad[2]["message"]})
	var ws_bad = yield(wait(stream, stream.track(model, "limits-bad").solve(lc["target"], {"limits": "Soft"})), "completed")
	emit("error", {"what": "ws_bad_limits", "code": ws_bad[2]["code"], "message": ws_bad[2]["message"]})
	# One bad frame in an array message: the message is not sent, each of its requests is answered with the error.
	var frame = stream.send_many([stream.track(model, "limits-frame").request(lc["target"]),
		{"op": "solve", "model": model, "target": lc["target"], "limits": "x"}])
	var codes = []
	for id in frame:
		var refused = yield(wait(stream, id), "completed")
		codes.append(refused[2]["code"] if refused[2] != null else "answered")
	emit("ws_many_bad_limits", {"codes": codes})


func get_tree_idle():
	yield(self, "idle_frame")


func conversion(k: int, c: Dictionary) -> void:
	var axes = {"godot": LimbSpace.GODOT, "unity": LimbSpace.UNITY, "unreal": LimbSpace.UNREAL,
		"cmu": LimbSpace.CMU, "deepmimic": LimbSpace.DEEPMIMIC}
	var space = LimbSpace.new(LimbSpace.quat_from_wxyz(c["parent_wxyz"]), LimbSpace._vec(c["origin"]), axes[c["engine"]], axes[c["model_axes"]])
	var rest = LimbSpace.quat_from_wxyz(c["rest_wxyz"])
	var to_limb = []
	var back = []
	for p in c["points"]:
		var l = space.to_limb(LimbSpace._vec(p))
		to_limb.append(l)
		back.append(space.to_world(l))
	var rot_limb = []
	var rot_back = []
	for wxyz in c["rotations"]:
		var l = space.rotation_to_limb(LimbSpace.quat_from_wxyz(wxyz), rest)
		rot_limb.append(LimbSpace.wxyz(l))
		rot_back.append(LimbSpace.wxyz(space.rotation_to_world(LimbSpace.wxyz(l), rest)))
	emit("conversion", {"case": k, "to_limb": to_limb, "round_trip": back, "rot_to_limb": rot_limb, "rot_round_trip": rot_back})


# Aiming: a bone turned by aim() points its +Y axis at the target.
func aim_check() -> void:
	var current = Basis(Vector3(1, 0.5, -0.2).normalized(), 0.7)
	var target = Vector3(3, -2, 1)
	var aimed = LimbSpace.aim(current, Vector3(1, 1, 1), target)
	emit("aim", {"axis": aimed.xform(Vector3(0, 1, 0)), "wanted": (target - Vector3(1, 1, 1)).normalized(),
		"determinant": aimed.determinant()})


# A leg Skeleton with the model's bone offsets (CMU axes are Godot's), turned and moved in the
# world: its limb space comes from the bones, the answer is posed by aiming, and the posed
# joints are read back in world space.
func skeleton_check():
	var model = plan["model"]
	var space_answer = yield(answer_of(client, client.model_space(model)), "completed")
	var rest = space_answer["rest_positions"]
	var skeleton = Skeleton.new()
	root.add_child(skeleton)
	skeleton.global_transform = Transform(Basis(Vector3(0, 1, 0), 0.6), Vector3(2, 30, -4))
	var names = ["pelvis", "hip", "knee", "ankle", "toe"]
	for n in names:
		skeleton.add_bone(n)
	# The pelvis carries a rest rotation of its own, as rigs' pelvis bones do.
	skeleton.set_bone_rest(0, Transform(Basis(Vector3(1, 0, 0), 0.3), Vector3(0, 18, 0)))
	var pelvis_rest = skeleton.get_bone_rest(0)
	for i in range(1, names.size()):
		skeleton.set_bone_parent(i, i - 1)
		var offset = LimbSpace._vec(rest[i - 1]) - (LimbSpace._vec(rest[i - 2]) if i > 1 else Vector3())
		if i == 1:
			offset = pelvis_rest.basis.xform_inv(Vector3(-1.2, -1.6, 0.7))  # the hip, placed in character axes
		# Each bone's +Y axis points at its child (as imported rigs do): rest rotations differ per bone.
		var to_child = (LimbSpace._vec(rest[i]) - LimbSpace._vec(rest[i - 1])) if i < names.size() - 1 else Vector3(0, 0, 1)
		var global_basis = Basis(LimbSpace.arc(Vector3(0, 1, 0), to_child.normalized()))
		var parent_global = LimbSpace.global_rest(skeleton, i - 1).basis
		if i > 1:
			offset = parent_global.xform_inv(offset)  # a bone's rest origin is in its parent's frame
		skeleton.set_bone_rest(i, Transform(parent_global.inverse() * global_basis, offset))
	# The pelvis moved away from its rest pose (the character leans).
	skeleton.set_bone_pose(0, Transform(Basis(Vector3(0, 0, 1), 0.2), Vector3()))
	var space = LimbSpace.from_skeleton(skeleton, 0, 1, LimbSpace.GODOT, LimbSpace.CMU)
	var target = plan["targets"][1]
	var world_target = space.to_world(target)
	var answer = yield(answer_of(client, client.solve(model, space.to_limb(world_target), {"refine": true})), "completed")
	space.pose_skeleton(skeleton, [1, 2, 3], answer)
	var posed = []
	for b in [1, 2, 3, 4]:
		posed.append(skeleton.global_transform.xform(skeleton.get_bone_global_pose(b).origin))
	emit("skeleton", {"posed": posed, "wanted": space.world_points(answer), "target_world": world_target,
		"limb_target": space.to_limb(world_target), "answer": answer})

