// The reconnect tests' rig (tests/clients/rigs.py) played by the C# client: two tracks, one frame
// in flight per track, through a relay in front of a replica the test kills or restarts. Prints
// one JSON line per answer (its frame, track and target: the test finds its id on the wire),
// reconnect and failure.
using System;
using System.Collections.Generic;
using System.IO;
using System.Threading.Tasks;
using Iik;

static class ReconnectCheck
{
    static readonly object output = new object();

    static int Main(string[] args)
    {
        try
        {
            var plan = (Dictionary<string, object>)IikJson.Parse(File.ReadAllText(args[0]));
            Run(plan).Wait();
            return 0;
        }
        catch (Exception err)
        {
            Console.Error.WriteLine("ReconnectCheck failed: " + err);
            return 1;
        }
    }

    static void Emit(string kind, Dictionary<string, object> fields)
    {
        fields["kind"] = kind;
        lock (output) Console.WriteLine(IikJson.Write(fields));  // the Reconnected event comes from another thread
    }

    static Vec3 V(object o) { var l = (List<object>)o; return new Vec3((double)l[0], (double)l[1], (double)l[2]); }

    static async Task Run(Dictionary<string, object> plan)
    {
        var options = new StreamOptions
        {
            ApiKey = (string)plan["api_key"],
            Reconnect = (bool)plan["reconnect"],
            GiveUpAfter = plan["give_up_after"] == null ? (TimeSpan?)null : TimeSpan.FromSeconds((double)plan["give_up_after"]),
        };
        using (var stream = await IikStream.ConnectAsync((string)plan["url"], options))
        {
            stream.Reconnected += r => Emit("reconnected", new Dictionary<string, object> {
                { "attempts", (double)r.Attempts }, { "code", r.CloseStatus.HasValue ? (object)(double)r.CloseStatus.Value : null },
                { "resent", new List<object>(Array.ConvertAll(r.Resent, id => (object)(double)id)) } });
            stream.Closed += err => Emit("closed", new Dictionary<string, object> { { "code", err == null ? null : err.Code } });
            var tracks = new List<IikTrack>();
            foreach (var name in (List<object>)plan["tracks"]) tracks.Add(stream.Track((string)plan["model"], (string)name));
            var path = (List<object>)plan["path"];
            int frames = (int)(double)plan["frames"];
            for (int frame = 0; frame < frames; frame++)
            {
                var target = V(path[frame % path.Count]);
                var answers = new List<Task<Solution>>();
                foreach (var track in tracks) answers.Add(track.SolveAsync(target));  // both in flight, then both awaited
                IikException failure = null;
                for (int i = 0; i < tracks.Count; i++)
                {
                    var line = new Dictionary<string, object> { { "frame", (double)frame }, { "track", tracks[i].Name }, { "target", target.ToArray() } };
                    try
                    {
                        line["tracked"] = (await answers[i]).Tracked;
                    }
                    catch (IikException err)
                    {
                        line["error"] = new Dictionary<string, object> { { "code", err.Code }, { "message", err.Message } };
                        failure = err;
                    }
                    Emit("answer", line);
                }
                if (failure != null)
                {
                    Emit("failed", new Dictionary<string, object> { { "code", failure.Code }, { "message", failure.Message } });
                    break;
                }
            }
            Emit("done", new Dictionary<string, object>());
        }
    }
}
