// Drives the C# client against a running server as the plan file says, and prints one JSON
// line per answer; tests/clients/test_csharp.py compares them with the server's own answers.
using System;
using System.Collections.Generic;
using System.IO;
using System.Threading.Tasks;
using Iik;

static class ClientCheck
{
    static Dictionary<string, object> plan;

    static int Main(string[] args)
    {
        try
        {
            plan = (Dictionary<string, object>)IikJson.Parse(File.ReadAllText(args[0]));
            Run().Wait();
            return 0;
        }
        catch (Exception err)
        {
            Console.Error.WriteLine("ClientCheck failed: " + err);
            return 1;
        }
    }

    static void Emit(string kind, Dictionary<string, object> fields)
    {
        fields["kind"] = kind;
        Console.WriteLine(IikJson.Write(fields));
    }

    static Vec3 V(object o) { var l = (List<object>)o; return new Vec3((double)l[0], (double)l[1], (double)l[2]); }
    static Quat Q(object o) { var l = (List<object>)o; return new Quat((double)l[0], (double)l[1], (double)l[2], (double)l[3]); }
    static List<Vec3> Vs(object o) { return ((List<object>)o).ConvertAll(V); }

    static object Typed(Solution s)
    {
        var positions = new List<object>();
        foreach (var p in s.Positions) positions.Add(p.ToArray());
        var quats = new List<object>();
        foreach (var j in s.Joints) quats.Add(j.Rotation.ToArray());
        return new Dictionary<string, object> {
            { "dofs", s.Dofs }, { "positions", positions }, { "end_effector", s.EndEffector.ToArray() },
            { "error", s.Error }, { "reachable", s.Reachable }, { "neuron", s.Neuron.HasValue ? (object)(double)s.Neuron.Value : null },
            { "refined", s.Refined }, { "iterations", (double)s.Iterations }, { "quaternions", quats },
            { "tracked", s.Tracked }, { "limit_excess_deg", s.LimitExcessDeg },
            { "end_effector_orientation_wxyz", s.EndEffectorOrientation.HasValue ? s.EndEffectorOrientation.Value.ToArray() : null },
            { "orientation_error_deg", s.OrientationErrorDeg.HasValue ? (object)s.OrientationErrorDeg.Value : null },
        };
    }

    static async Task Run()
    {
        string url = (string)plan["url"], model = (string)plan["model"];
        var targets = Vs(plan["targets"]);
        using (var client = new IikClient(url))
        {
            for (int i = 0; i < targets.Count; i++)
            {
                var s = await client.SolveAsync(model, targets[i]);
                Emit("http_solve", new Dictionary<string, object> { { "i", (double)i }, { "answer", s.Raw }, { "typed", Typed(s) } });
                var r = await client.SolveAsync(model, targets[i], new SolveOptions { Refine = true });
                Emit("http_refine", new Dictionary<string, object> { { "i", (double)i }, { "answer", r.Raw } });
            }
            var batch = await client.SolveBatchAsync(model, targets);
            Emit("http_batch", new Dictionary<string, object> { { "answers", batch.ConvertAll(b => (object)b.Raw) } });
            var oc0 = (Dictionary<string, object>)plan["orientation_case"];
            var sixDof = await client.SolveBatchAsync(model, targets, new SolveOptions { Refine = true },
                orientations: new Quat?[] { Q(oc0["orientation"]), null, null }, hints: new Vec3?[] { null, new Vec3(0, -7, 5), null });
            Emit("http_batch_6dof", new Dictionary<string, object> { { "answers", sixDof.ConvertAll(b => (object)b.Raw) } });
            var cands = await client.CandidatesAsync(model, targets[0], 4);
            Emit("http_candidates", new Dictionary<string, object> { { "answers", cands.ConvertAll(b => (object)b.Raw) } });
            var detail = await client.ModelAsync(model);
            Emit("http_detail", new Dictionary<string, object> { { "answer", detail } });
            var space = await client.SpaceAsync(model);
            var axes = Axes.FromSpace(model, space);
            Emit("space", new Dictionary<string, object> { { "answer", space }, { "forward", axes.Forward.ToArray() },
                                                           { "up", axes.Up.ToArray() }, { "right", axes.Right.ToArray() } });
            try { await client.SolveAsync("cmu/no_such_limb", targets[0]); }
            catch (IikException err) { Emit("error", new Dictionary<string, object> { { "what", "unknown_model" }, { "status", (double)err.Status }, { "code", err.Code } }); }
            try { await client.SolveAsync(model, targets[0], new SolveOptions { Orientation = new Quat(1, 1, 1, 1) }); }
            catch (IikException err) { Emit("error", new Dictionary<string, object> { { "what", "non_unit_orientation" }, { "status", (double)err.Status }, { "code", err.Code }, { "message", err.Message } }); }
            var oc = plan["orientation_case"] as Dictionary<string, object>;
            if (oc != null)
            {
                var o = await client.SolveAsync(model, V(oc["target"]), new SolveOptions { Refine = true, Orientation = Q(oc["orientation"]) });
                Emit("http_orientation", new Dictionary<string, object> { { "answer", o.Raw }, { "typed", Typed(o) } });
            }
        }
        try { new IikClient("localhost:8000"); }
        catch (ArgumentException err) { Emit("error", new Dictionary<string, object> { { "what", "bad_url" }, { "message", err.Message } }); }

        using (var stream = await IikStream.ConnectAsync(url))
        {
            for (int i = 0; i < targets.Count; i++)
            {
                var s = await stream.SolveAsync(model, targets[i]);
                Emit("ws_solve", new Dictionary<string, object> { { "i", (double)i }, { "answer", s.Raw } });
            }
            var requests = new List<StreamRequest>();
            foreach (var t in targets) requests.Add(new StreamRequest { Model = model, Target = t, Options = new SolveOptions { Refine = true } });
            var many = await stream.ManyAsync(requests);
            Emit("ws_many", new Dictionary<string, object> { { "answers", new List<object>(many) } });
            try { await stream.SolveAsync("cmu/no_such_limb", targets[0]); }
            catch (IikException err) { Emit("error", new Dictionary<string, object> { { "what", "ws_unknown_model" }, { "code", err.Code } }); }

            var path = Vs(plan["track_path"]);
            var track = stream.Track(model, "check-track");
            for (int i = 0; i < path.Count; i++)
            {
                var s = await track.SolveAsync(path[i]);
                Emit("ws_track", new Dictionary<string, object> { { "i", (double)i }, { "answer", s.Raw } });
            }
            track.Reset();
            var fresh = await track.SolveAsync(path[0]);
            Emit("ws_track_reset", new Dictionary<string, object> { { "answer", fresh.Raw } });

            // Compact answers: the same path on a new track with only the dofs, an array message
            // with three fields, and a field the server does not know.
            var compact = stream.Track(model, "check-compact");
            compact.Fields = new[] { "dofs" };
            for (int i = 0; i < path.Count; i++)
            {
                var s = await compact.SolveAsync(path[i]);
                Emit("ws_track_fields", new Dictionary<string, object> { { "i", (double)i }, { "answer", s.Raw }, { "typed_dofs", s.Dofs } });
            }
            var few = new List<StreamRequest>();
            foreach (var t in targets) few.Add(new StreamRequest { Model = model, Target = t, Options = new SolveOptions { Refine = true },
                                                                   Fields = new[] { "dofs", "error", "reachable" } });
            Emit("ws_many_fields", new Dictionary<string, object> { { "answers", new List<object>(await stream.ManyAsync(few)) } });
            try { await stream.SolveAsync(model, targets[0], fields: new[] { "dofs", "pose" }); }
            catch (IikException err) { Emit("error", new Dictionary<string, object> { { "what", "ws_unknown_field" }, { "code", err.Code }, { "message", err.Message } }); }
        }

        await LimitsCheck(url);
        await PoseCheck(url, model);

        var cases = (List<object>)plan["conversions"];
        for (int k = 0; k < cases.Count; k++)
        {
            var c = (Dictionary<string, object>)cases[k];
            var space = new LimbSpace(Q(c["parent_wxyz"]), V(c["origin"]), Named((string)c["engine"]), Named((string)c["model_axes"]));
            var rest = Q(c["rest_wxyz"]);
            var toLimb = new List<object>(); var back = new List<object>();
            foreach (var p in Vs(c["points"])) { var l = space.ToLimb(p); toLimb.Add(l.ToArray()); back.Add(space.ToWorld(l).ToArray()); }
            var rotLimb = new List<object>(); var rotBack = new List<object>();
            foreach (var o in ((List<object>)c["rotations"]).ConvertAll(Q))
            {
                var l = space.RotationToLimb(o, rest); rotLimb.Add(l.ToArray()); rotBack.Add(space.RotationToWorld(l, rest).ToArray());
            }
            Emit("conversion", new Dictionary<string, object> { { "case", (double)k }, { "to_limb", toLimb }, { "round_trip", back },
                                                                { "rot_to_limb", rotLimb }, { "rot_round_trip", rotBack } });
        }
    }

    // The engine guide's recipe in Unity's axes: a character turned 30 degrees and leaning, its
    // limb space from the pelvis, the answer posed by aiming bones whose rest rotations differ,
    // then forward kinematics of the posed bones (each bone's child along its local +Y).
    // SolveOptions.Limits over HTTP and on a track's frame, for a target only "soft" meets.
    static async Task LimitsCheck(string url)
    {
        var lc = (Dictionary<string, object>)plan["limits_case"];
        string model = (string)lc["model"];
        var target = V(lc["target"]);
        var limits = new[] { SolveOptions.StrictLimits, SolveOptions.SoftLimits };
        using (var client = new IikClient(url))
        {
            foreach (var l in limits)
            {
                var s = await client.SolveAsync(model, target, new SolveOptions { Refine = true, Limits = l });
                Emit("http_limits", new Dictionary<string, object> { { "limits", l }, { "answer", s.Raw }, { "typed", Typed(s) } });
            }
            try { await client.SolveAsync(model, target, new SolveOptions { Refine = true, Limits = "hard" }); }
            catch (ArgumentException err) { Emit("error", new Dictionary<string, object> { { "what", "bad_limits" }, { "message", err.Message } }); }
        }
        using (var stream = await IikStream.ConnectAsync(url))
        {
            foreach (var l in limits)
            {
                var s = await stream.Track(model, "limits-" + l).SolveAsync(target, new SolveOptions { Limits = l });
                Emit("ws_limits_track", new Dictionary<string, object> { { "limits", l }, { "answer", s.Raw } });
            }
        }
    }

    static async Task PoseCheck(string url, string model)
    {
        using (var client = new IikClient(url))
        {
            var pelvis = Quat.AxisAngle(Vec3.UnitY, 30) * Quat.AxisAngle(Vec3.UnitX, 10);
            var hip = new Vec3(0.4, 9.0, -2.0);
            var space = new LimbSpace(pelvis, hip, Axes.Unity, Axes.FromSpace(model, await client.SpaceAsync(model)));
            var targets = Vs(plan["targets"]);
            Vec3 worldTarget = space.ToWorld(targets[1]);
            var answer = await client.SolveAsync(model, space.ToLimb(worldTarget), new SolveOptions { Refine = true });
            var wanted = new List<Vec3>();
            foreach (var p in answer.Positions) wanted.Add(space.ToWorld(p));
            // Bones start in an arbitrary pose with arbitrary rest twists.
            var rotations = new[] { Quat.AxisAngle(new Vec3(1, 2, 3), 50), Quat.AxisAngle(new Vec3(-1, 0, 2), 120), Quat.AxisAngle(Vec3.UnitZ, -70) };
            var position = hip;
            var posed = new List<object> { position.ToArray() };
            for (int i = 0; i < rotations.Length; i++)
            {
                double length = (answer.Positions[i + 1] - answer.Positions[i]).Length;
                rotations[i] = Aim.Bone(rotations[i], position, Vec3.UnitY, wanted[i + 1]);
                position = position + rotations[i].Rotate(Vec3.UnitY) * length;
                posed.Add(position.ToArray());
            }
            var wantedList = wanted.ConvertAll(w => (object)w.ToArray());
            Emit("pose", new Dictionary<string, object> { { "posed", posed }, { "wanted", wantedList }, { "target_world", worldTarget.ToArray() },
                                                          { "error", answer.Error } });
        }
    }

    static Axes Named(string name)
    {
        switch (name)
        {
            case "unity": return Axes.Unity;
            case "godot": return Axes.Godot;
            case "unreal": return Axes.Unreal;
            default: return Axes.ForSkeleton(name);
        }
    }
}
