extends Reference
# Converts between Godot's world space and a model's limb space.
#
# Limb space is the frame of the limb's parent joint (the pelvis for a leg, the clavicle or
# chest for an arm), moved so that the limb's first joint (hip, shoulder) is the origin, in the
# axes of the capture data the model was trained on. Godot is right-handed, Y up; characters
# (glTF) face +Z, their right is -X: the same axes as the CMU clips, so for the cmu models the
# change of axes is the identity. Lengths are not scaled here: send "limb_length" (your
# character's limb length in Godot units) with each request and the answer is in your units.
#
#   var space = LimbSpace.new(pelvis_world_basis, hip_world_position, LimbSpace.GODOT, LimbSpace.CMU)
#   var target = space.to_limb(foot_target.global_transform.origin)
#
# Godot 4: extends RefCounted; Quat is Quaternion, Transform is Transform3D.

# A character frame as a Basis whose columns are forward, up and right, in that system's coordinates.
const GODOT = Basis(Vector3(0, 0, 1), Vector3(0, 1, 0), Vector3(-1, 0, 0))
const UNITY = Basis(Vector3(0, 0, 1), Vector3(0, 1, 0), Vector3(1, 0, 0))  # left-handed, Y up
const UNREAL = Basis(Vector3(1, 0, 0), Vector3(0, 0, 1), Vector3(0, 1, 0))  # left-handed, Z up
const CMU = Basis(Vector3(0, 0, 1), Vector3(0, 1, 0), Vector3(-1, 0, 0))  # right-handed, Y up, facing +Z
const DEEPMIMIC = Basis(Vector3(1, 0, 0), Vector3(0, 1, 0), Vector3(0, 0, 1))  # right-handed, Y up, facing +X

var parent: Basis  # parent frame -> world (Godot coordinates), rotation only
var change: Basis  # Godot coordinates -> model coordinates
var to_limb_basis: Basis
var origin: Vector3  # the first joint's world position


# parent_rotation (Basis or Quat): the parent joint's world rotation in the character's
# convention, identity when the character stands in its rest pose facing +Z. For a bone of a
# Skeleton use from_skeleton(), which removes the bone's own rest rotation.
func _init(parent_rotation, first_joint_world: Vector3, engine_axes: Basis = GODOT, model_axes: Basis = CMU) -> void:
	parent = (Basis(parent_rotation) if typeof(parent_rotation) == TYPE_QUAT else parent_rotation).orthonormalized()
	change = model_axes * engine_axes.transposed()
	to_limb_basis = change * parent.transposed()
	origin = first_joint_world


# Model axes from a model's /space answer ({"forward": "+Z", "up": "+Y", "right": "-X", ...});
# null when the server does not know them (data other than the shipped sets).
static func axes_from_space(space: Dictionary):
	var columns = []
	for key in ["forward", "up", "right"]:
		var text = space.get(key)
		if typeof(text) != TYPE_STRING or text.length() != 2 or not (text[0] in ["+", "-"]) or not (text[1] in ["X", "Y", "Z"]):
			push_error("iik: the model's space has no %s axis: give your data's axes yourself" % key)
			return null
		var v = Vector3()
		v["xyz".find(text[1].to_lower())] = -1.0 if text[0] == "-" else 1.0
		columns.append(v)
	return Basis(columns[0], columns[1], columns[2])


static func axes_for_skeleton(skeleton_name: String) -> Basis:
	if skeleton_name == "deepmimic":
		return DEEPMIMIC
	if skeleton_name != "cmu":
		push_error("iik: no known axes for skeleton '%s': build a Basis of your data's forward, up, right" % skeleton_name)
	return CMU


func to_limb(world: Vector3) -> Vector3:
	return to_limb_basis.xform(world - origin)


func to_world(limb) -> Vector3:
	return to_limb_basis.transposed().xform(_vec(limb)) + origin


func direction_to_limb(world: Vector3) -> Vector3:
	return to_limb_basis.xform(world)


# A bone's world rotation to a limb-space rotation, e.g. for "orientation". rest: the bone's
# rest rotation in the character frame (identity for rigs built like BVH, bones without rest rotation).
func rotation_to_limb(world_rotation: Quat, rest: Quat = Quat()) -> Quat:
	var m = change * parent.transposed() * Basis(world_rotation) * Basis(rest).inverse() * change.transposed()
	return _positive(Quat(m.orthonormalized()))


# A limb-space rotation (an answer's "end_effector_orientation_wxyz", as Quat or [w, x, y, z]) to world.
func rotation_to_world(limb_rotation, rest: Quat = Quat()) -> Quat:
	var q = limb_rotation if typeof(limb_rotation) == TYPE_QUAT else quat_from_wxyz(limb_rotation)
	var m = parent * change.transposed() * Basis(q) * change * Basis(rest)
	return _positive(Quat(m.orthonormalized()))


# A joint's local rotation ("quaternion_wxyz") in Godot axes: the bone's local rotation for rigs built like the BVH.
func local_rotation_to_engine(wxyz) -> Quat:
	var m = change.transposed() * Basis(quat_from_wxyz(wxyz)) * change
	return _positive(Quat(m.orthonormalized()))


# The limb space of a leg or arm of a Skeleton: parent_bone (pelvis) and first_bone (thigh).
static func from_skeleton(skeleton: Skeleton, parent_bone: int, first_bone: int, engine_axes: Basis = GODOT, model_axes: Basis = CMU):
	var world = skeleton.global_transform
	var pose = skeleton.get_bone_global_pose(parent_bone)
	var rest = global_rest(skeleton, parent_bone)
	# The parent's rotation away from its rest pose, seen in world axes (the skeleton node's
	# frame is the character's).
	var rotation = world.basis.orthonormalized() * pose.basis.orthonormalized() * rest.basis.orthonormalized().inverse()
	var hip = world.xform(skeleton.get_bone_global_pose(first_bone).origin)
	return load("res://addons/iik/limb_space.gd").new(rotation, hip, engine_axes, model_axes)


static func global_rest(skeleton: Skeleton, bone: int) -> Transform:
	var t = skeleton.get_bone_rest(bone)
	var p = skeleton.get_bone_parent(bone)
	while p >= 0:
		t = skeleton.get_bone_rest(p) * t
		p = skeleton.get_bone_parent(p)
	return t


# --- aiming bones at the answer's joint positions (works whatever the rig's rest axes) -------

# The bone's new world rotation: its current one turned by the shortest arc so that its axis
# (Godot bones point along +Y) points from bone_position at target. Pose from the first joint
# to the last, re-reading each bone's position.
static func aim(current: Basis, bone_position: Vector3, target: Vector3, bone_axis: Vector3 = Vector3(0, 1, 0)) -> Basis:
	var now = current.xform(bone_axis).normalized()
	var want = (target - bone_position).normalized()
	return Basis(arc(now, want)) * current


# The shortest rotation turning direction a onto direction b.
static func arc(a: Vector3, b: Vector3) -> Quat:
	var d = a.dot(b)
	if d < -1.0 + 1e-6:
		var axis = a.cross(Vector3(1, 0, 0) if abs(a.x) < 0.9 else Vector3(0, 1, 0)).normalized()
		return Quat(axis, PI)
	var c = a.cross(b)
	return Quat(c.x, c.y, c.z, 1.0 + d).normalized()


# Poses a Skeleton's chain from an answer by aiming: bones[i] (the hip, knee, ankle, ...) is
# turned so that it points at the answer's next joint (bones[i + 1], then the end effector).
# Works whatever the rig's rest axes are, as long as each bone's child lies along its +Y axis
# (Godot's and Blender's convention; pass bone_axis otherwise). The bones keep their own
# lengths: send limb_length so the answer has your rig's proportions. Godot 4: same calls.
func pose_skeleton(skeleton: Skeleton, bones: Array, solution: Dictionary, bone_axis: Vector3 = Vector3(0, 1, 0)) -> void:
	var to_skeleton = skeleton.global_transform.affine_inverse()
	var points = world_points(solution)
	for i in range(bones.size()):
		var pose = skeleton.get_bone_global_pose(bones[i])  # skeleton space, parents already posed
		var target = to_skeleton.xform(points[i + 1])
		var basis = aim(pose.basis.orthonormalized(), pose.origin, target, bone_axis)
		skeleton.set_bone_global_pose_override(bones[i], Transform(basis, pose.origin), 1.0, true)


# Every world position of an answer ("positions": chain joints, then the end effector).
func world_points(solution: Dictionary) -> Array:
	var out = []
	for p in solution["positions"]:
		out.append(to_world(p))
	return out


static func quat_from_wxyz(wxyz) -> Quat:
	return Quat(wxyz[1], wxyz[2], wxyz[3], wxyz[0])


static func wxyz(q: Quat) -> Array:
	return [q.w, q.x, q.y, q.z]


static func _vec(v) -> Vector3:
	return v if typeof(v) == TYPE_VECTOR3 else Vector3(v[0], v[1], v[2])


static func _positive(q: Quat) -> Quat:
	return Quat(-q.x, -q.y, -q.z, -q.w) if q.w < 0 else q
