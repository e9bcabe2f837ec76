// The WebSocket stream /v1/stream (System.Net.WebSockets, as Unity ships it): one connection,
// many requests in flight, answers matched by id; tracks keep a limb's answers continuous.
//
//   using (var stream = await IikStream.ConnectAsync("http://127.0.0.1:8000"))
//   {
//       var leftFoot = stream.Track("cmu/left_leg", "left_foot");
//       Solution s = await leftFoot.SolveAsync(target);        // every frame
//   }
using System;
using System.Collections.Concurrent;
using System.Collections.Generic;
using System.IO;
using System.Net.WebSockets;
using System.Text;
using System.Threading;
using System.Threading.Tasks;

namespace Iik
{
    /// <summary>One request of an array message (e.g. the four limbs of one VR frame).</summary>
    public sealed class StreamRequest
    {
        public string Op = "solve";
        public string Model;
        public Vec3 Target;
        public SolveOptions Options;
        /// <summary>Name of a track (solve only): the connection answers it continuously.</summary>
        public string Track;
        public bool Reset;
        public double[] Dofs;            // refine
        public int? MaxCandidates;       // candidates
        public double? MaxDistance;      // candidates

        internal Dictionary<string, object> ToJson(long id)
        {
            if (Op != "solve" && Op != "candidates" && Op != "refine")
                throw new ArgumentException("op must be solve, candidates or refine, got '" + Op + "'");
            IikClient.ModelPath(Model);  // checks the id's shape
            var body = new Dictionary<string, object> { { "id", (double)id }, { "op", Op }, { "model", Model }, { "target", Target.ToArray() } };
            if (Options != null) Options.WriteTo(body);
            if (Op != "solve") body.Remove("refine");
            if (Track != null) body["track"] = Track;
            if (Reset) body["reset"] = true;
            if (Dofs != null) body["dofs"] = Dofs;
            if (MaxCandidates.HasValue) body["max_candidates"] = (double)MaxCandidates.Value;
            if (MaxDistance.HasValue) body["max_distance"] = MaxDistance.Value;
            return body;
        }
    }

    public sealed class IikStream : IDisposable
    {
        readonly ClientWebSocket socket;
        readonly ConcurrentDictionary<long, TaskCompletionSource<object>> pending = new ConcurrentDictionary<long, TaskCompletionSource<object>>();
        readonly SemaphoreSlim sendLock = new SemaphoreSlim(1, 1);
        readonly CancellationTokenSource closing = new CancellationTokenSource();
        long nextId;
        Task receiver;

        IikStream(ClientWebSocket socket) { this.socket = socket; }

        /// <param name="baseUrl">The service's HTTP URL ("http://host:port"); the stream is ws://host:port/v1/stream.</param>
        public static async Task<IikStream> ConnectAsync(string baseUrl, CancellationToken cancel = default(CancellationToken))
        {
            string http = IikClient.CheckUrl(baseUrl);
            var uri = new Uri("ws" + http.Substring(4) + "/v1/stream");
            var socket = new ClientWebSocket();
            try
            {
                await socket.ConnectAsync(uri, cancel).ConfigureAwait(false);
            }
            catch (WebSocketException err)
            {
                socket.Dispose();
                throw new IikException(null, "connection_error", "cannot open " + uri + ": " + err.Message);
            }
            var stream = new IikStream(socket);
            stream.receiver = Task.Run(stream.ReceiveLoop);
            return stream;
        }

        /// <summary>A named track of one model on this connection (a foot, a hand).</summary>
        public IikTrack Track(string model, string name) { return new IikTrack(this, model, name); }

        public async Task<Solution> SolveAsync(string model, Vec3 target, SolveOptions options = null, string track = null, bool reset = false)
        {
            var result = await RequestAsync(new StreamRequest { Model = model, Target = target, Options = options, Track = track, Reset = reset }).ConfigureAwait(false);
            return Solution.FromJson(result);
        }

        public async Task<List<Solution>> CandidatesAsync(string model, Vec3 target, int maxCandidates = 8, double? maxDistance = null)
        {
            var result = (Dictionary<string, object>)await RequestAsync(new StreamRequest { Op = "candidates", Model = model, Target = target, MaxCandidates = maxCandidates, MaxDistance = maxDistance }).ConfigureAwait(false);
            return ((List<object>)result["candidates"]).ConvertAll(Solution.FromJson);
        }

        public async Task<Solution> RefineAsync(string model, Vec3 target, double[] dofs, SolveOptions options = null)
        {
            return Solution.FromJson(await RequestAsync(new StreamRequest { Op = "refine", Model = model, Target = target, Dofs = dofs, Options = options }).ConfigureAwait(false));
        }

        /// <summary>The answer's <c>result</c>; an error answer throws <see cref="IikException"/>.</summary>
        public async Task<object> RequestAsync(StreamRequest request)
        {
            var answers = await ManyAsync(new[] { request }, single: true).ConfigureAwait(false);
            return answers[0];
        }

        /// <summary>
        /// Several requests in one message, answered in one message (all four limbs of a frame).
        /// Results in order; an error answer of any request throws after all arrived.
        /// </summary>
        public Task<object[]> ManyAsync(IList<StreamRequest> requests) { return ManyAsync(requests, single: false); }

        async Task<object[]> ManyAsync(IList<StreamRequest> requests, bool single)
        {
            var bodies = new List<object>();
            var waits = new Task<object>[requests.Count];
            for (int i = 0; i < requests.Count; i++)
            {
                long id = Interlocked.Increment(ref nextId);
                var tcs = new TaskCompletionSource<object>(TaskCreationOptions.RunContinuationsAsynchronously);
                pending[id] = tcs;
                waits[i] = tcs.Task;
                bodies.Add(requests[i].ToJson(id));
            }
            await SendTextAsync(IikJson.Write(single ? bodies[0] : bodies)).ConfigureAwait(false);
            return await Task.WhenAll(waits).ConfigureAwait(false);
        }

        async Task SendTextAsync(string text)
        {
            var bytes = new ArraySegment<byte>(Encoding.UTF8.GetBytes(text));
            await sendLock.WaitAsync().ConfigureAwait(false);
            try
            {
                await socket.SendAsync(bytes, WebSocketMessageType.Text, true, closing.Token).ConfigureAwait(false);
            }
            finally
            {
                sendLock.Release();
            }
        }

        async Task ReceiveLoop()
        {
            var buffer = new byte[64 * 1024];
            Exception failure = null;
            try
            {
                while (socket.State == WebSocketState.Open)
                {
                    using (var message = new MemoryStream())
                    {
                        WebSocketReceiveResult part;
                        do
                        {
                            part = await socket.ReceiveAsync(new ArraySegment<byte>(buffer), closing.Token).ConfigureAwait(false);
                            if (part.MessageType == WebSocketMessageType.Close) throw new IikException(null, "connection_closed", "the server closed the stream (" + part.CloseStatus + ")");
                            message.Write(buffer, 0, part.Count);
                        } while (!part.EndOfMessage);
                        Dispatch(IikJson.Parse(Encoding.UTF8.GetString(message.ToArray())));
                    }
                }
            }
            catch (Exception err)
            {
                failure = err;
            }
            // Whatever ended the loop, nobody waits forever.
            var reason = failure as IikException ?? new IikException(null, "connection_closed", failure != null ? failure.Message : "the stream is closed");
            foreach (var id in pending.Keys)
            {
                TaskCompletionSource<object> tcs;
                if (pending.TryRemove(id, out tcs)) tcs.TrySetException(reason);
            }
        }

        void Dispatch(object message)
        {
            var list = message as List<object>;
            if (list != null)
            {
                foreach (var item in list) Dispatch(item);
                return;
            }
            var answer = message as Dictionary<string, object>;
            if (answer == null) return;
            object idValue;
            answer.TryGetValue("id", out idValue);
            TaskCompletionSource<object> tcs;
            if (!(idValue is double) || !pending.TryRemove((long)(double)idValue, out tcs))
            {
                // An error about a message the server could not read has id null: fail the oldest wait.
                if (idValue == null) FailOldest(answer);
                return;
            }
            object error;
            if (answer.TryGetValue("error", out error)) tcs.TrySetException(IikException.FromError(null, error, "error answer"));
            else tcs.TrySetResult(answer["result"]);
        }

        void FailOldest(Dictionary<string, object> answer)
        {
            long oldest = long.MaxValue;
            foreach (var id in pending.Keys) oldest = Math.Min(oldest, id);
            TaskCompletionSource<object> tcs;
            if (oldest != long.MaxValue && pending.TryRemove(oldest, out tcs))
                tcs.TrySetException(IikException.FromError(null, answer.ContainsKey("error") ? answer["error"] : null, "error answer"));
        }

        public async Task CloseAsync()
        {
            if (socket.State == WebSocketState.Open)
            {
                try { await socket.CloseAsync(WebSocketCloseStatus.NormalClosure, "bye", CancellationToken.None).ConfigureAwait(false); }
                catch (WebSocketException) { }
            }
            closing.Cancel();
            if (receiver != null) { try { await receiver.ConfigureAwait(false); } catch (Exception) { } }
        }

        public void Dispose()
        {
            CloseAsync().Wait(TimeSpan.FromSeconds(5));
            socket.Dispose();
        }
    }

    /// <summary>
    /// One limb followed over time: the server answers each frame starting from the track's last
    /// answer (<c>tracked: true</c>), so the posture moves smoothly. <see cref="Reset"/> after a cut or teleport.
    /// </summary>
    public sealed class IikTrack
    {
        readonly IikStream stream;
        public readonly string Model, Name;
        bool resetNext;

        internal IikTrack(IikStream stream, string model, string name)
        {
            IikClient.ModelPath(model);
            if (string.IsNullOrEmpty(name) || name.Length > 64)
                throw new ArgumentException("a track name holds 1 to 64 characters of A-Z a-z 0-9 _ . : -");
            this.stream = stream;
            Model = model;
            Name = name;
        }

        /// <summary>The next frame's answer starts afresh.</summary>
        public void Reset() { resetNext = true; }

        public Task<Solution> SolveAsync(Vec3 target, SolveOptions options = null)
        {
            bool reset = resetNext;
            resetNext = false;
            return stream.SolveAsync(Model, target, options, Name, reset);
        }

        /// <summary>This frame as a request of an array message (<see cref="IikStream.ManyAsync"/>).</summary>
        public StreamRequest Request(Vec3 target, SolveOptions options = null)
        {
            bool reset = resetNext;
            resetNext = false;
            return new StreamRequest { Model = Model, Target = target, Options = options, Track = Name, Reset = reset };
        }
    }
}
