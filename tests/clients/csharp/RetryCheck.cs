// The HTTP retry and API key cases (tests/clients/doors.py) played by the C# client: one solve
// per case, then one on a stream, each printed as a JSON line.
using System;
using System.Collections.Generic;
using System.IO;
using System.Threading.Tasks;
using Iik;

static class RetryCheck
{
    static int Main(string[] args)
    {
        try
        {
            Run((Dictionary<string, object>)IikJson.Parse(File.ReadAllText(args[0]))).Wait();
            return 0;
        }
        catch (Exception err)
        {
            Console.Error.WriteLine("RetryCheck failed: " + err);
            return 1;
        }
    }

    static void Emit(string kind, Dictionary<string, object> fields)
    {
        fields["kind"] = kind;
        Console.WriteLine(IikJson.Write(fields));
    }

    static async Task Run(Dictionary<string, object> plan)
    {
        string url = (string)plan["url"], model = (string)plan["model"], key = (string)plan["api_key"];
        var t = (List<object>)plan["target"];
        var target = new Vec3((double)t[0], (double)t[1], (double)t[2]);
        using (var client = new IikClient(url, apiKey: key))
        {
            foreach (Dictionary<string, object> c in (List<object>)plan["cases"])
            {
                client.Retry = (bool)c["retry"];
                var line = new Dictionary<string, object> { { "case", c["name"] } };
                try
                {
                    line["answer"] = (await client.SolveAsync(model, target)).Raw;
                    line["ok"] = true;
                }
                catch (IikException err)
                {
                    line["ok"] = false;
                    line["status"] = err.Status.HasValue ? (object)(double)err.Status.Value : null;
                    line["code"] = err.Code;
                }
                Emit("http", line);
            }
        }
        using (var stream = await IikStream.ConnectAsync(url, new StreamOptions { ApiKey = key }))
        {
            var s = await stream.SolveAsync(model, target);
            Emit("stream", new Dictionary<string, object> { { "answer", s.Raw } });
        }
    }
}
