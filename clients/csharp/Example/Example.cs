// The C# client's smallest complete use, as a console program (Mono or any .NET), from clients/csharp:
//
//   mcs -r:System.Net.Http.dll -target:library -out:Iik.dll *.cs
//   mcs -r:System.Net.Http.dll -r:Iik.dll -out:Example.exe Example/Example.cs
//   mono Example.exe http://127.0.0.1:8000
//
// IIK_API_KEY, if set, is sent as the key. A character stands with its right hip at Hip, facing
// +Z in Unity's axes, its leg 0.92 m long; its foot follows a small circle on the floor in front
// of it. One HTTP solve first, then the same leg as a track on the stream, frame by frame: each
// answer starts from the one before. In Unity the same calls go in a MonoBehaviour's Start and
// Update (docs/engines.md, section 10).
using System;
using System.Threading.Tasks;
using Iik;

static class Example
{
    const string Model = "cmu/right_leg";
    const double LegLength = 0.92;  // hip to knee to ankle to toe, metres: answers come back in metres
    const int Frames = 12;
    static readonly Vec3 Hip = new Vec3(0.1, 0.95, 0.0);  // the right hip, in world space (Unity: +X is the character's right)

    // Where the foot should be at frame i: a circle of 5 cm on the floor, in front and to the right.
    static Vec3 FootTarget(int i)
    {
        double angle = 2 * Math.PI * i / Frames;
        return new Vec3(0.32 + 0.05 * Math.Cos(angle), 0.13, 0.18 + 0.05 * Math.Sin(angle));
    }

    static int Main(string[] args)
    {
        string url = args.Length > 0 ? args[0] : "http://127.0.0.1:8000";
        try
        {
            Run(url, Environment.GetEnvironmentVariable("IIK_API_KEY")).Wait();
            return 0;
        }
        catch (AggregateException err) when (err.InnerException is IikException)
        {
            Console.Error.WriteLine("Example: " + err.InnerException.Message);
            return 1;
        }
    }

    static async Task Run(string url, string key)
    {
        if (string.IsNullOrEmpty(key)) key = null;
        Console.WriteLine("Example: " + url + ", " + Model);
        // Limb space: the hip at the origin, the pelvis's axes (here the character stands upright).
        var space = new LimbSpace(Quat.Identity, Hip, Axes.Unity, Axes.Cmu);
        using (var client = new IikClient(url, apiKey: key))
        {
            Solution s = await client.SolveAsync(Model, space.ToLimb(FootTarget(0)), new SolveOptions { Refine = true, LimbLength = LegLength });
            Console.WriteLine("http solve: toe at " + space.ToWorld(s.EndEffector) + ", " + s.Error.ToString("0.0000") + " m from the target");
        }
        using (var stream = await IikStream.ConnectAsync(url, new StreamOptions { ApiKey = key }))
        {
            stream.Reconnected += r => Console.WriteLine("the stream came back after " + r.Attempts + " attempt(s)");
            IikTrack foot = stream.Track(Model, "right_foot");
            for (int i = 0; i < Frames; i++)
            {
                Solution s = await foot.SolveAsync(space.ToLimb(FootTarget(i)), new SolveOptions { LimbLength = LegLength });
                Console.WriteLine("frame " + i + ": toe " + s.Error.ToString("0.0000") + " m from the target, knee at "
                                  + space.ToWorld(s.Positions[1]) + ", tracked: " + s.Tracked);
            }
        }
        Console.WriteLine("Example: done");
    }
}
