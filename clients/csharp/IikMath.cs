// Vectors, rotations and the conversion between an engine's world space and a model's limb space.
//
// Own small types rather than UnityEngine's, so that the same file compiles under plain Mono and
// .NET (and in tests); inside Unity the implicit conversions at the bottom turn them into
// Vector3 / Quaternion and back. Doubles throughout: the server answers with full precision.
using System;

namespace Iik
{
    public struct Vec3
    {
        public double X, Y, Z;

        public Vec3(double x, double y, double z) { X = x; Y = y; Z = z; }

        public static Vec3 operator +(Vec3 a, Vec3 b) { return new Vec3(a.X + b.X, a.Y + b.Y, a.Z + b.Z); }
        public static Vec3 operator -(Vec3 a, Vec3 b) { return new Vec3(a.X - b.X, a.Y - b.Y, a.Z - b.Z); }
        public static Vec3 operator -(Vec3 a) { return new Vec3(-a.X, -a.Y, -a.Z); }
        public static Vec3 operator *(Vec3 a, double s) { return new Vec3(a.X * s, a.Y * s, a.Z * s); }
        public static Vec3 operator *(double s, Vec3 a) { return a * s; }

        public static double Dot(Vec3 a, Vec3 b) { return a.X * b.X + a.Y * b.Y + a.Z * b.Z; }

        public static Vec3 Cross(Vec3 a, Vec3 b)
        {
            return new Vec3(a.Y * b.Z - a.Z * b.Y, a.Z * b.X - a.X * b.Z, a.X * b.Y - a.Y * b.X);
        }

        public double Length { get { return Math.Sqrt(Dot(this, this)); } }

        public Vec3 Normalized
        {
            get
            {
                double n = Length;
                if (n < 1e-12) throw new ArgumentException("cannot normalise a zero vector");
                return this * (1.0 / n);
            }
        }

        public double[] ToArray() { return new[] { X, Y, Z }; }

        public override string ToString() { return "(" + X + ", " + Y + ", " + Z + ")"; }

        public static readonly Vec3 Zero = new Vec3(0, 0, 0);
        public static readonly Vec3 UnitX = new Vec3(1, 0, 0);
        public static readonly Vec3 UnitY = new Vec3(0, 1, 0);
        public static readonly Vec3 UnitZ = new Vec3(0, 0, 1);
    }

    /// <summary>A unit quaternion, w, x, y, z (the order the API uses: <c>quaternion_wxyz</c>).</summary>
    public struct Quat
    {
        public double W, X, Y, Z;

        public Quat(double w, double x, double y, double z) { W = w; X = x; Y = y; Z = z; }

        public static readonly Quat Identity = new Quat(1, 0, 0, 0);

        public static Quat operator *(Quat a, Quat b)
        {
            return new Quat(
                a.W * b.W - a.X * b.X - a.Y * b.Y - a.Z * b.Z,
                a.W * b.X + a.X * b.W + a.Y * b.Z - a.Z * b.Y,
                a.W * b.Y - a.X * b.Z + a.Y * b.W + a.Z * b.X,
                a.W * b.Z + a.X * b.Y - a.Y * b.X + a.Z * b.W);
        }

        public Quat Inverse { get { return new Quat(W, -X, -Y, -Z); } }

        public Quat Normalized
        {
            get
            {
                double n = Math.Sqrt(W * W + X * X + Y * Y + Z * Z);
                return new Quat(W / n, X / n, Y / n, Z / n);
            }
        }

        public Vec3 Rotate(Vec3 v) { return ToMatrix() * v; }

        public static Quat AxisAngle(Vec3 axis, double degrees)
        {
            Vec3 a = axis.Normalized;
            double half = degrees * Math.PI / 360.0, s = Math.Sin(half);
            return new Quat(Math.Cos(half), a.X * s, a.Y * s, a.Z * s);
        }

        /// <summary>The shortest rotation turning direction <paramref name="from"/> onto <paramref name="to"/>.</summary>
        public static Quat FromTo(Vec3 from, Vec3 to)
        {
            Vec3 a = from.Normalized, b = to.Normalized;
            double d = Vec3.Dot(a, b);
            if (d < -1 + 1e-12)
            {
                // Opposite directions: any axis perpendicular to a does.
                Vec3 axis = Vec3.Cross(a, Math.Abs(a.X) < 0.9 ? Vec3.UnitX : Vec3.UnitY);
                return AxisAngle(axis, 180);
            }
            Vec3 c = Vec3.Cross(a, b);
            return new Quat(1 + d, c.X, c.Y, c.Z).Normalized;
        }

        public Mat3 ToMatrix()
        {
            double w = W, x = X, y = Y, z = Z;
            return new Mat3(
                1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y));
        }

        /// <summary>The quaternion of a proper rotation matrix, with w &gt;= 0.</summary>
        public static Quat FromMatrix(Mat3 m)
        {
            double trace = m.M00 + m.M11 + m.M22;
            Quat q;
            if (trace > 0)
            {
                double s = Math.Sqrt(trace + 1) * 2;
                q = new Quat(0.25 * s, (m.M21 - m.M12) / s, (m.M02 - m.M20) / s, (m.M10 - m.M01) / s);
            }
            else if (m.M00 > m.M11 && m.M00 > m.M22)
            {
                double s = Math.Sqrt(1 + m.M00 - m.M11 - m.M22) * 2;
                q = new Quat((m.M21 - m.M12) / s, 0.25 * s, (m.M01 + m.M10) / s, (m.M02 + m.M20) / s);
            }
            else if (m.M11 > m.M22)
            {
                double s = Math.Sqrt(1 + m.M11 - m.M00 - m.M22) * 2;
                q = new Quat((m.M02 - m.M20) / s, (m.M01 + m.M10) / s, 0.25 * s, (m.M12 + m.M21) / s);
            }
            else
            {
                double s = Math.Sqrt(1 + m.M22 - m.M00 - m.M11) * 2;
                q = new Quat((m.M10 - m.M01) / s, (m.M02 + m.M20) / s, (m.M12 + m.M21) / s, 0.25 * s);
            }
            q = q.Normalized;
            return q.W < 0 ? new Quat(-q.W, -q.X, -q.Y, -q.Z) : q;
        }

        public double[] ToArray() { return new[] { W, X, Y, Z }; }

        public override string ToString() { return "(" + W + ", " + X + ", " + Y + ", " + Z + ")"; }
    }

    /// <summary>A 3x3 matrix acting on column vectors (row-major fields: Mrc).</summary>
    public struct Mat3
    {
        public double M00, M01, M02, M10, M11, M12, M20, M21, M22;

        public Mat3(double m00, double m01, double m02, double m10, double m11, double m12, double m20, double m21, double m22)
        {
            M00 = m00; M01 = m01; M02 = m02; M10 = m10; M11 = m11; M12 = m12; M20 = m20; M21 = m21; M22 = m22;
        }

        public static Mat3 FromColumns(Vec3 a, Vec3 b, Vec3 c)
        {
            return new Mat3(a.X, b.X, c.X, a.Y, b.Y, c.Y, a.Z, b.Z, c.Z);
        }

        public static readonly Mat3 Identity = new Mat3(1, 0, 0, 0, 1, 0, 0, 0, 1);

        public Mat3 Transposed { get { return new Mat3(M00, M10, M20, M01, M11, M21, M02, M12, M22); } }

        public double Determinant
        {
            get { return M00 * (M11 * M22 - M12 * M21) - M01 * (M10 * M22 - M12 * M20) + M02 * (M10 * M21 - M11 * M20); }
        }

        public static Vec3 operator *(Mat3 m, Vec3 v)
        {
            return new Vec3(m.M00 * v.X + m.M01 * v.Y + m.M02 * v.Z,
                            m.M10 * v.X + m.M11 * v.Y + m.M12 * v.Z,
                            m.M20 * v.X + m.M21 * v.Y + m.M22 * v.Z);
        }

        public static Mat3 operator *(Mat3 a, Mat3 b)
        {
            return new Mat3(
                a.M00 * b.M00 + a.M01 * b.M10 + a.M02 * b.M20, a.M00 * b.M01 + a.M01 * b.M11 + a.M02 * b.M21, a.M00 * b.M02 + a.M01 * b.M12 + a.M02 * b.M22,
                a.M10 * b.M00 + a.M11 * b.M10 + a.M12 * b.M20, a.M10 * b.M01 + a.M11 * b.M11 + a.M12 * b.M21, a.M10 * b.M02 + a.M11 * b.M12 + a.M12 * b.M22,
                a.M20 * b.M00 + a.M21 * b.M10 + a.M22 * b.M20, a.M20 * b.M01 + a.M21 * b.M11 + a.M22 * b.M21, a.M20 * b.M02 + a.M21 * b.M12 + a.M22 * b.M22);
        }
    }

    /// <summary>
    /// A character frame: the directions of the character's forward, up and right in some
    /// coordinate system. Engines and capture data disagree on all three and on handedness;
    /// two <c>Axes</c> define the fixed change of coordinates between them.
    /// </summary>
    public sealed class Axes
    {
        public readonly string Name;
        public readonly Vec3 Forward, Up, Right;

        public Axes(string name, Vec3 forward, Vec3 up, Vec3 right)
        {
            Name = name;
            Forward = forward.Normalized;
            Up = up.Normalized;
            Right = right.Normalized;
            double det = Frame.Determinant;
            if (Math.Abs(Math.Abs(det) - 1) > 1e-6)
                throw new ArgumentException("forward, up and right of " + name + " must be perpendicular");
        }

        /// <summary>+1 for a right-handed system, -1 for a left-handed one (forward, up, right as given).</summary>
        public bool RightHanded
        {
            // In a right-handed system right = forward x up; in a left-handed one right = up x forward.
            get { return Vec3.Dot(Vec3.Cross(Forward, Up), Right) > 0; }
        }

        /// <summary>Columns forward, up, right.</summary>
        public Mat3 Frame { get { return Mat3.FromColumns(Forward, Up, Right); } }

        /// <summary>Coordinates in <paramref name="from"/> to coordinates in <paramref name="to"/>.</summary>
        public static Mat3 Change(Axes from, Axes to)
        {
            return to.Frame * from.Frame.Transposed;
        }

        // Engines (the conventions of their character assets).
        /// <summary>Unity: left-handed, Y up, characters face +Z, right is +X.</summary>
        public static readonly Axes Unity = new Axes("unity", Vec3.UnitZ, Vec3.UnitY, Vec3.UnitX);
        /// <summary>Godot: right-handed, Y up, characters (glTF) face +Z, right is -X.</summary>
        public static readonly Axes Godot = new Axes("godot", Vec3.UnitZ, Vec3.UnitY, -Vec3.UnitX);
        /// <summary>Unreal: left-handed, Z up, characters face +X, right is +Y.</summary>
        public static readonly Axes Unreal = new Axes("unreal", Vec3.UnitX, Vec3.UnitZ, Vec3.UnitY);

        // Capture data of the shipped models (BVH is right-handed).
        /// <summary>The CMU clips: right-handed, Y up, facing +Z, right is -X (units: about 5.6 cm each).</summary>
        public static readonly Axes Cmu = new Axes("cmu", Vec3.UnitZ, Vec3.UnitY, -Vec3.UnitX);
        /// <summary>The DeepMimic clips: right-handed, Y up, facing +X, right is +Z (metres).</summary>
        public static readonly Axes DeepMimic = new Axes("deepmimic", Vec3.UnitX, Vec3.UnitY, Vec3.UnitZ);

        /// <summary>
        /// The model's axes from its <c>GET /v1/models/{id}/space</c> answer ("up": "+Y", "forward": "+Z",
        /// "right": "-X"); throws when the server does not know them (data other than the shipped sets).
        /// </summary>
        public static Axes FromSpace(string name, System.Collections.Generic.IDictionary<string, object> space)
        {
            return new Axes(name, Signed(space, "forward"), Signed(space, "up"), Signed(space, "right"));
        }

        static Vec3 Signed(System.Collections.Generic.IDictionary<string, object> space, string key)
        {
            object value;
            string text = space.TryGetValue(key, out value) ? value as string : null;
            if (text == null || text.Length != 2 || (text[0] != '+' && text[0] != '-') || "XYZ".IndexOf(text[1]) < 0)
                throw new ArgumentException("the model's space has no " + key + " axis (got " + (text ?? "null") + "): give the data's axes yourself");
            double sign = text[0] == '-' ? -1 : 1;
            return text[1] == 'X' ? new Vec3(sign, 0, 0) : text[1] == 'Y' ? new Vec3(0, sign, 0) : new Vec3(0, 0, sign);
        }

        /// <summary>The model axes for a skeleton name of the shipped models ("cmu", "deepmimic").</summary>
        public static Axes ForSkeleton(string skeleton)
        {
            switch (skeleton)
            {
                case "cmu": return Cmu;
                case "deepmimic": return DeepMimic;
                default: throw new ArgumentException("no known axes for skeleton '" + skeleton + "': build an Axes from your capture data's forward, up and right");
            }
        }
    }

    /// <summary>
    /// Converts between an engine's world space and a model's limb space.
    /// Limb space is the frame of the limb's parent joint (the pelvis for a leg, the clavicle or
    /// chest for an arm), moved so that the limb's first joint (hip, shoulder) is the origin.
    /// </summary>
    /// <remarks>
    /// <c>parentRotation</c> is the parent joint's world rotation in the character's convention:
    /// identity when the character stands in its rest pose facing the engine's forward. For a rig
    /// whose parent bone has rest axes of its own, pass
    /// <c>parentWorldRotation * Inverse(parentRestRotationInCharacter)</c> (see <see cref="FromBone"/>).
    /// Lengths are not scaled here: send <c>limb_length</c> (your character's limb length, in
    /// engine units) with each request and the server answers in your units.
    /// </remarks>
    public sealed class LimbSpace
    {
        readonly Mat3 parent;      // P: parent frame -> world (engine coordinates)
        readonly Mat3 change;      // C: engine coordinates -> model coordinates
        readonly Mat3 toLimb;      // C * P^T
        public readonly Vec3 Origin;  // the first joint's world position

        public LimbSpace(Quat parentRotation, Vec3 firstJointWorldPosition, Axes engine, Axes model)
        {
            parent = parentRotation.Normalized.ToMatrix();
            change = Axes.Change(engine, model);
            toLimb = change * parent.Transposed;
            Origin = firstJointWorldPosition;
        }

        /// <summary>From a parent bone's world rotation and its rest rotation in the character frame.</summary>
        public static LimbSpace FromBone(Quat parentWorldRotation, Quat parentRestRotation, Vec3 firstJointWorldPosition,
                                         Axes engine, Axes model)
        {
            return new LimbSpace(parentWorldRotation * parentRestRotation.Inverse, firstJointWorldPosition, engine, model);
        }

        public Vec3 ToLimb(Vec3 world) { return toLimb * (world - Origin); }

        public Vec3 ToWorld(Vec3 limb) { return toLimb.Transposed * limb + Origin; }

        /// <summary>A direction (no translation), e.g. a pole vector, to limb space.</summary>
        public Vec3 DirectionToLimb(Vec3 world) { return toLimb * world; }

        public Vec3 DirectionToWorld(Vec3 limb) { return toLimb.Transposed * limb; }

        /// <summary>
        /// A bone's world rotation to a limb-space rotation (e.g. for <c>orientation</c>).
        /// <paramref name="restRotation"/> is the bone's rest rotation in the character frame
        /// (identity for rigs whose rest bones carry no rotation, as in BVH).
        /// </summary>
        public Quat RotationToLimb(Quat worldRotation, Quat restRotation)
        {
            Mat3 m = change * parent.Transposed * worldRotation.ToMatrix() * restRotation.Inverse.ToMatrix() * change.Transposed;
            return Quat.FromMatrix(m);
        }

        public Quat RotationToLimb(Quat worldRotation) { return RotationToLimb(worldRotation, Quat.Identity); }

        /// <summary>A limb-space rotation (e.g. <c>end_effector_orientation_wxyz</c>) to the bone's world rotation.</summary>
        public Quat RotationToWorld(Quat limbRotation, Quat restRotation)
        {
            Mat3 m = parent * change.Transposed * limbRotation.ToMatrix() * change * restRotation.ToMatrix();
            return Quat.FromMatrix(m);
        }

        public Quat RotationToWorld(Quat limbRotation) { return RotationToWorld(limbRotation, Quat.Identity); }

        /// <summary>
        /// A joint's local rotation from the answer (<c>quaternion_wxyz</c>) in engine axes: for rigs
        /// built like the BVH (rest bones without rotation), assign it as the bone's local rotation.
        /// </summary>
        public Quat LocalRotationToEngine(Quat modelLocal)
        {
            return Quat.FromMatrix(change.Transposed * modelLocal.ToMatrix() * change);
        }
    }

    /// <summary>Posing bones by aiming them at the answer's joint positions (works across rigs).</summary>
    public static class Aim
    {
        /// <summary>
        /// The bone's new world rotation: its current one turned by the shortest arc so that the
        /// bone axis (in the bone's local frame, e.g. +Y for Blender-made rigs) points at <paramref name="target"/>.
        /// Pose bones from the first joint to the last, re-reading each bone's position.
        /// </summary>
        public static Quat Bone(Quat currentWorldRotation, Vec3 boneWorldPosition, Vec3 localBoneAxis, Vec3 target)
        {
            Vec3 now = currentWorldRotation.Rotate(localBoneAxis);
            return Quat.FromTo(now, target - boneWorldPosition) * currentWorldRotation;
        }

        /// <summary>
        /// The world rotation that points <paramref name="localBoneAxis"/> at <paramref name="target"/> and
        /// turns <paramref name="localBendAxis"/> (the knee's or elbow's hinge axis) onto <paramref name="bendNormal"/>,
        /// e.g. the normal of the plane through the answer's hip, knee and ankle.
        /// </summary>
        public static Quat BoneWithBend(Vec3 boneWorldPosition, Vec3 localBoneAxis, Vec3 localBendAxis, Vec3 target, Vec3 bendNormal)
        {
            Mat3 want = Orthonormal(target - boneWorldPosition, bendNormal);
            Mat3 local = Orthonormal(localBoneAxis, localBendAxis);
            return Quat.FromMatrix(want * local.Transposed);
        }

        /// <summary>The normal of the plane through three joints (a limb's bend plane).</summary>
        public static Vec3 BendNormal(Vec3 a, Vec3 b, Vec3 c) { return Vec3.Cross(b - a, c - b).Normalized; }

        static Mat3 Orthonormal(Vec3 primary, Vec3 secondary)
        {
            Vec3 a = primary.Normalized;
            Vec3 b = (secondary - a * Vec3.Dot(secondary, a)).Normalized;
            return Mat3.FromColumns(a, b, Vec3.Cross(a, b));
        }
    }

#if UNITY_5_3_OR_NEWER
    public static class UnityConversions
    {
        public static UnityEngine.Vector3 ToUnity(this Vec3 v) { return new UnityEngine.Vector3((float)v.X, (float)v.Y, (float)v.Z); }
        public static Vec3 ToIik(this UnityEngine.Vector3 v) { return new Vec3(v.x, v.y, v.z); }
        // Unity's Quaternion is (x, y, z, w); the API's is w, x, y, z.
        public static UnityEngine.Quaternion ToUnity(this Quat q) { return new UnityEngine.Quaternion((float)q.X, (float)q.Y, (float)q.Z, (float)q.W); }
        public static Quat ToIik(this UnityEngine.Quaternion q) { return new Quat(q.w, q.x, q.y, q.z); }
    }
#endif
}
