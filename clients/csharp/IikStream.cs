// The WebSocket stream /v1/stream (System.Net.WebSockets, as Unity ships it): one session,
// many requests in flight, answers matched by id; tracks keep a limb's answers continuous; a
// lost connection is reconnected and every unanswered request sent again (see IikStream).
//
//   var options = new StreamOptions { ApiKey = key };          // optional; Reconnect is on by default
//   using (var stream = await IikStream.ConnectAsync("http://127.0.0.1:8000", options))
//   {
//       stream.Reconnected += r => Console.WriteLine("back after " + r.Attempts + " attempt(s)");
//       var leftFoot = stream.Track("cmu/left_leg", "left_foot");
//       Solution s = await leftFoot.SolveAsync(target);        // every frame
//       // Inside the captured ranges only (reachable: false where they do not reach):
//       s = await leftFoot.SolveAsync(target, new SolveOptions { Limits = SolveOptions.StrictLimits });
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
        /// <summary>Only these Solution fields in the answer (e.g. { "dofs" }: about 200 bytes a leg instead of 1.5 kB); null: all.
        /// The fields not asked stay at their defaults in the <see cref="Solution"/>.</summary>
        public string[] Fields;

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
            if (Fields != null)
            {
                if (Fields.Length == 0) throw new ArgumentException("fields must name at least one Solution field (null: all)");
                body["fields"] = Fields;
            }
            return body;
        }
    }

    /// <summary>How a stream connects, and how it comes back when its connection is lost.</summary>
    public sealed class StreamOptions
    {
        /// <summary>Sent as "Authorization: Bearer &lt;key&gt;" with the upgrade request (each reconnect's too); null: none.</summary>
        public string ApiKey;
        /// <summary>Reconnect when the connection is lost (default true); false: the lost connection fails every request waiting.</summary>
        public bool Reconnect = true;
        /// <summary>Attempt n (from 0) waits a random time between half and all of min(MaxDelay, FirstDelay * 2^n).</summary>
        public TimeSpan FirstDelay = TimeSpan.FromMilliseconds(50);
        public TimeSpan MaxDelay = TimeSpan.FromSeconds(2);
        /// <summary>Time without a connection before giving up; null: never.</summary>
        public TimeSpan? GiveUpAfter = TimeSpan.FromSeconds(30);
    }

    /// <summary>What <see cref="IikStream.Reconnected"/> tells.</summary>
    public sealed class Reconnection
    {
        /// <summary>Connection attempts it took (1: the first one succeeded).</summary>
        public int Attempts;
        /// <summary>The lost connection's close status (1012: the server restarted); null when it just dropped.</summary>
        public int? CloseStatus;
        public string Reason;
        /// <summary>Ids of the requests sent again: they had no answer when the connection was lost.</summary>
        public long[] Resent;
    }

    /// <summary>
    /// One stream session. A lost connection (the server closed it, with 1012 when it restarts, or
    /// it dropped) is reconnected with capped exponential backoff and jitter; every request sent
    /// and not answered is sent again with its id, and each track's next frame goes out with
    /// <c>reset: true</c>, so the track starts afresh on the new connection. <see cref="Reconnected"/>
    /// reports it; <see cref="Closed"/> reports the end of the stream.
    /// </summary>
    public sealed class IikStream : IDisposable
    {
        // Close statuses that say a message itself was refused: sending it again would be refused again.
        static readonly int[] FinalCloseStatuses = { 1002, 1003, 1007, 1008, 1009, 1010 };

        readonly Uri uri;
        readonly StreamOptions options;
        ClientWebSocket socket;  // the current connection: replaced, under sendLock, by a reconnect
        readonly ConcurrentDictionary<long, TaskCompletionSource<object>> pending = new ConcurrentDictionary<long, TaskCompletionSource<object>>();
        // Held while a message is registered and written, and while a reconnect sends everything
        // unanswered again: a message then goes out either before the connection is replaced (and
        // again after, if unanswered) or after, on the new one; never twice on one connection.
        readonly SemaphoreSlim sendLock = new SemaphoreSlim(1, 1);
        readonly CancellationTokenSource closing = new CancellationTokenSource();
        readonly object gate = new object();  // guards the fields below
        readonly LinkedList<Outgoing> unanswered = new LinkedList<Outgoing>();
        readonly Dictionary<long, LinkedListNode<Outgoing>> messageOf = new Dictionary<long, LinkedListNode<Outgoing>>();
        readonly HashSet<string> tracks = new HashSet<string>();  // every (model, track) named on this stream
        HashSet<string> fresh = new HashSet<string>();  // tracks whose next frame goes out with reset: true
        readonly Random jitter = new Random();
        IikException ended;  // why the stream ended, once it has
        volatile bool closedByCaller;
        long nextId;
        Task receiver;

        /// <summary>Raised (on a thread-pool thread) once the stream is connected again; in Unity, hand it to the main thread.</summary>
        public event Action<Reconnection> Reconnected;
        /// <summary>Raised once when the stream ends: null when closed by the caller, else why (connection_lost).</summary>
        public event Action<IikException> Closed;

        sealed class Outgoing
        {
            public List<Dictionary<string, object>> Bodies;
            public bool Single;
            public string Text() { return IikJson.Write(Single ? (object)Bodies[0] : Bodies.ConvertAll(b => (object)b)); }
        }

        IikStream(Uri uri, StreamOptions options, ClientWebSocket socket)
        {
            this.uri = uri;
            this.options = options;
            this.socket = socket;
        }

        /// <param name="baseUrl">The service's HTTP URL ("http://host:port"); the stream is ws://host:port/v1/stream.</param>
        public static Task<IikStream> ConnectAsync(string baseUrl, CancellationToken cancel = default(CancellationToken))
        {
            return ConnectAsync(baseUrl, null, cancel);
        }

        /// <summary>The first connection is not retried: a wrong URL or key is said at once.</summary>
        public static async Task<IikStream> ConnectAsync(string baseUrl, StreamOptions options, CancellationToken cancel = default(CancellationToken))
        {
            string http = IikClient.CheckUrl(baseUrl);
            options = options ?? new StreamOptions();
            IikClient.CheckKey(options.ApiKey);
            if (options.FirstDelay <= TimeSpan.Zero || options.MaxDelay < options.FirstDelay)
                throw new ArgumentException("StreamOptions needs 0 < FirstDelay <= MaxDelay");
            var uri = new Uri("ws" + http.Substring(4) + "/v1/stream");
            var socket = await OpenAsync(uri, options, cancel).ConfigureAwait(false);
            var stream = new IikStream(uri, options, socket);
            stream.receiver = Task.Run(stream.RunAsync);
            return stream;
        }

        static async Task<ClientWebSocket> OpenAsync(Uri uri, StreamOptions options, CancellationToken cancel)
        {
            var socket = new ClientWebSocket();
            if (options.ApiKey != null) socket.Options.SetRequestHeader("Authorization", "Bearer " + options.ApiKey);
            try
            {
                await socket.ConnectAsync(uri, cancel).ConfigureAwait(false);
                return socket;
            }
            catch (WebSocketException err)
            {
                socket.Dispose();
                int? status = RefusedStatus(err);
                string code = status == 401 ? "unauthorized" : status.HasValue ? "http_error" : "connection_error";
                throw new IikException(status, code, "cannot open " + uri + ": " + err.Message);
            }
        }

        /// <summary>The HTTP status a server refused the upgrade with, read from the exception's message (.NET gives it no other way).</summary>
        static int? RefusedStatus(WebSocketException err)
        {
            var match = System.Text.RegularExpressions.Regex.Match(err.Message ?? "", @"status code '(\d{3})'");
            return match.Success ? int.Parse(match.Groups[1].Value) : (int?)null;
        }

        /// <summary>A named track of one model on this stream (a foot, a hand).</summary>
        public IikTrack Track(string model, string name) { return new IikTrack(this, model, name); }

        /// <param name="fields">only these Solution fields in the answer (see <see cref="StreamRequest.Fields"/>); null: all</param>
        public async Task<Solution> SolveAsync(string model, Vec3 target, SolveOptions options = null, string track = null, bool reset = false,
                                               string[] fields = null)
        {
            var result = await RequestAsync(new StreamRequest { Model = model, Target = target, Options = options, Track = track, Reset = reset, Fields = fields }).ConfigureAwait(false);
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
            var entry = new Outgoing { Bodies = new List<Dictionary<string, object>>(), Single = single };
            var waits = new Task<object>[requests.Count];
            var ids = new long[requests.Count];
            for (int i = 0; i < requests.Count; i++)
            {
                ids[i] = Interlocked.Increment(ref nextId);
                entry.Bodies.Add(requests[i].ToJson(ids[i]));
            }
            await sendLock.WaitAsync().ConfigureAwait(false);
            try
            {
                if (ended != null) throw ended;
                lock (gate)
                {
                    for (int i = 0; i < ids.Length; i++)
                    {
                        var tcs = new TaskCompletionSource<object>(TaskCreationOptions.RunContinuationsAsynchronously);
                        pending[ids[i]] = tcs;
                        waits[i] = tcs.Task;
                        Note(entry.Bodies[i]);
                    }
                    var node = unanswered.AddLast(entry);  // kept until answered: sent again after a reconnect
                    foreach (var id in ids) messageOf[id] = node;
                }
                try
                {
                    await socket.SendAsync(new ArraySegment<byte>(Encoding.UTF8.GetBytes(entry.Text())), WebSocketMessageType.Text, true, closing.Token).ConfigureAwait(false);
                }
                catch (Exception err)
                {
                    // The connection is gone: the receive loop sees it too, and sends this
                    // message again after reconnecting (or fails it with the others).
                    if (!(err is WebSocketException || err is ObjectDisposedException || err is InvalidOperationException
                          || err is IOException || err is OperationCanceledException)) throw;
                }
            }
            finally
            {
                sendLock.Release();
            }
            return await Task.WhenAll(waits).ConfigureAwait(false);
        }

        // Under gate: remembers the track, and puts reset on its first frame after a reconnect.
        void Note(Dictionary<string, object> body)
        {
            object track;
            if (!body.TryGetValue("track", out track)) return;
            string key = body["model"] + "\n" + track;
            tracks.Add(key);
            if (fresh.Remove(key)) body["reset"] = true;
        }

        sealed class Lost
        {
            public int? Status;
            public string Reason;
        }

        async Task RunAsync()
        {
            while (true)
            {
                Lost lost = await ReceiveUntilLost(socket).ConfigureAwait(false);
                if (closedByCaller)
                {
                    End(null);
                    return;
                }
                int waiting;
                lock (gate) waiting = pending.Count;
                string why = null;
                if (!options.Reconnect) why = "reconnect is off";
                else if (lost.Status.HasValue && Array.IndexOf(FinalCloseStatuses, lost.Status.Value) >= 0) why = "not reconnected: the server refused a message";
                Reconnection back = null;
                IikException failure = why != null ? LostError(lost.Reason, waiting, why) : null;
                if (failure == null)
                {
                    try { back = await ReconnectAsync(lost, waiting).ConfigureAwait(false); }
                    catch (IikException err) { failure = err; }
                }
                if (failure != null || back == null)
                {
                    End(closedByCaller ? null : failure);
                    return;
                }
                var handler = Reconnected;
                if (handler != null) handler(back);
            }
        }

        IikException LostError(string reason, int waiting, string why)
        {
            return new IikException(null, "connection_lost", uri + ": " + reason + "; " + waiting + " request(s) left unanswered (" + why + ")");
        }

        async Task<Lost> ReceiveUntilLost(ClientWebSocket current)
        {
            var buffer = new byte[64 * 1024];
            try
            {
                while (true)
                {
                    using (var message = new MemoryStream())
                    {
                        WebSocketReceiveResult part;
                        do
                        {
                            part = await current.ReceiveAsync(new ArraySegment<byte>(buffer), closing.Token).ConfigureAwait(false);
                            if (part.MessageType == WebSocketMessageType.Close)
                            {
                                int? status = part.CloseStatus.HasValue ? (int)part.CloseStatus.Value : (int?)null;
                                return new Lost { Status = status, Reason = "the server closed the stream with code " + status + (string.IsNullOrEmpty(part.CloseStatusDescription) ? "" : ": " + part.CloseStatusDescription) };
                            }
                            message.Write(buffer, 0, part.Count);
                        } while (!part.EndOfMessage);
                        Dispatch(IikJson.Parse(Encoding.UTF8.GetString(message.ToArray())));
                    }
                }
            }
            catch (Exception err)
            {
                return new Lost { Reason = "the connection dropped: " + err.Message };
            }
        }

        /// <summary>Connected again with every unanswered message sent again; throws connection_lost when giving up.</summary>
        async Task<Reconnection> ReconnectAsync(Lost lost, int waiting)
        {
            var started = System.Diagnostics.Stopwatch.StartNew();
            string last = lost.Reason;
            for (int attempt = 0; ; )
            {
                double ceiling = Math.Min(options.MaxDelay.TotalSeconds, options.FirstDelay.TotalSeconds * Math.Pow(2, Math.Min(attempt, 60)));
                TimeSpan wait;
                lock (jitter) wait = TimeSpan.FromSeconds(ceiling / 2 + jitter.NextDouble() * ceiling / 2);
                attempt++;
                if (options.GiveUpAfter.HasValue && started.Elapsed + wait > options.GiveUpAfter.Value)
                    throw LostError(lost.Reason, waiting, "no connection again within " + options.GiveUpAfter.Value.TotalSeconds + " s, " + (attempt - 1) + " attempt(s): " + last);
                try { await Task.Delay(wait, closing.Token).ConfigureAwait(false); }
                catch (OperationCanceledException) { return null; }  // closed by the caller
                ClientWebSocket next;
                try
                {
                    next = await OpenAsync(uri, options, closing.Token).ConfigureAwait(false);
                }
                catch (IikException err)
                {
                    // A 4xx other than 429 (a key no longer valid, a wrong path) will not change by trying again.
                    if (err.Status.HasValue && err.Status.Value >= 400 && err.Status.Value < 500 && err.Status.Value != 429) throw;
                    last = err.Message;
                    continue;
                }
                catch (Exception err)
                {
                    if (closing.IsCancellationRequested) return null;
                    last = err.Message;
                    continue;
                }
                var resent = new List<long>();
                await sendLock.WaitAsync().ConfigureAwait(false);
                try
                {
                    var old = socket;
                    socket = next;
                    old.Dispose();
                    var texts = new List<string>();
                    lock (gate)
                    {
                        fresh = new HashSet<string>(tracks);
                        foreach (var entry in unanswered)
                        {
                            foreach (var body in entry.Bodies)
                            {
                                Note(body);
                                resent.Add(Convert.ToInt64(body["id"]));
                            }
                            texts.Add(entry.Text());
                        }
                    }
                    foreach (var text in texts)
                        await next.SendAsync(new ArraySegment<byte>(Encoding.UTF8.GetBytes(text)), WebSocketMessageType.Text, true, closing.Token).ConfigureAwait(false);
                }
                catch (Exception err)
                {
                    if (closing.IsCancellationRequested) return null;
                    last = err.Message;  // lost again at once: keep trying
                    continue;
                }
                finally
                {
                    sendLock.Release();
                }
                return new Reconnection { Attempts = attempt, CloseStatus = lost.Status, Reason = lost.Reason, Resent = resent.ToArray() };
            }
        }

        // The stream ends: every request waiting fails with why, later ones at once.
        void End(IikException failure)
        {
            var reason = failure ?? new IikException(null, "closed", uri + ": the stream was closed");
            sendLock.Wait();
            try { ended = reason; }
            finally { sendLock.Release(); }
            lock (gate)
            {
                unanswered.Clear();
                messageOf.Clear();
            }
            foreach (var id in pending.Keys)
            {
                TaskCompletionSource<object> tcs;
                if (pending.TryRemove(id, out tcs)) tcs.TrySetException(reason);
            }
            var handler = Closed;
            if (handler != null) handler(failure);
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
            if (!(idValue is double))
            {
                // An error about a message the server could not read has id null: it is the oldest unanswered one.
                if (idValue == null) FailOldest(answer);
                return;
            }
            long id = (long)(double)idValue;
            Answered(id);
            TaskCompletionSource<object> tcs;
            if (!pending.TryRemove(id, out tcs)) return;
            object error;
            if (answer.TryGetValue("error", out error)) tcs.TrySetException(IikException.FromError(null, error, "error answer"));
            else tcs.TrySetResult(answer["result"]);
        }

        void Answered(long id)
        {
            lock (gate)
            {
                LinkedListNode<Outgoing> node;
                if (!messageOf.TryGetValue(id, out node)) return;
                foreach (var body in node.Value.Bodies) messageOf.Remove(Convert.ToInt64(body["id"]));
                unanswered.Remove(node);
            }
        }

        void FailOldest(Dictionary<string, object> answer)
        {
            Outgoing oldest = null;
            lock (gate)
            {
                if (unanswered.First == null) return;
                oldest = unanswered.First.Value;
            }
            foreach (var body in oldest.Bodies)
            {
                long id = Convert.ToInt64(body["id"]);
                Answered(id);
                TaskCompletionSource<object> tcs;
                if (pending.TryRemove(id, out tcs))
                    tcs.TrySetException(IikException.FromError(null, answer.ContainsKey("error") ? answer["error"] : null, "error answer"));
            }
        }

        public async Task CloseAsync()
        {
            closedByCaller = true;
            var current = socket;
            if (current.State == WebSocketState.Open)
            {
                // Only the close frame goes out here; the receive loop reads the server's.
                try
                {
                    await current.CloseOutputAsync(WebSocketCloseStatus.NormalClosure, "bye", CancellationToken.None).ConfigureAwait(false);
                    if (receiver != null) await Task.WhenAny(receiver, Task.Delay(TimeSpan.FromSeconds(2))).ConfigureAwait(false);
                }
                catch (Exception) { }
            }
            closing.Cancel();  // and a reconnect under way stops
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
        /// <summary>Only these Solution fields in each frame's answer, e.g. { "dofs" } (see <see cref="StreamRequest.Fields"/>);
        /// null (the default): all. The track moves on from its full answers either way.</summary>
        public string[] Fields;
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

        /// <summary>
        /// This frame's answer, started from the track's last one (<see cref="Solution.Tracked"/> from the
        /// second frame on). Keep one frame in flight per track. After a reconnect the stream sends the
        /// track's next frame with reset, so it starts afresh on the new connection. <c>options.Limits</c> holds
        /// for this frame: soft (the default) keeps a hand on its controller where the data's regions would not.
        /// </summary>
        public Task<Solution> SolveAsync(Vec3 target, SolveOptions options = null)
        {
            bool reset = resetNext;
            resetNext = false;
            return stream.SolveAsync(Model, target, options, Name, reset, Fields);
        }

        /// <summary>This frame as a request of an array message (<see cref="IikStream.ManyAsync"/>).</summary>
        public StreamRequest Request(Vec3 target, SolveOptions options = null)
        {
            bool reset = resetNext;
            resetNext = false;
            return new StreamRequest { Model = Model, Target = target, Options = options, Track = Name, Reset = reset, Fields = Fields };
        }
    }
}
