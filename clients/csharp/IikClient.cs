// HTTP client for the iik pose service (System.Net.Http only, as Unity ships it).
//
//   using (var client = new IikClient("http://127.0.0.1:8000", apiKey: key))   // the key is optional
//   {
//       Solution s = await client.SolveAsync("cmu/right_leg", new Vec3(1.5, -14.0, 2.0), new SolveOptions { Refine = true });
//   }
//
// Every target and position is in the model's limb space; LimbSpace converts from world space.
//
// Every request is idempotent, so one that meets a connection error, or a 503 (a draining server,
// a load balancer without a ready one), is sent once more: after its Retry-After when that is at
// most RetryAfterMax, else at once; a longer Retry-After, and a 503 deadline_exceeded, are thrown
// at once. Retry = false switches it off. The API key goes as "Authorization: Bearer <key>".
using System;
using System.Collections.Generic;
using System.Globalization;
using System.Net.Http;
using System.Net.Http.Headers;
using System.Text;
using System.Threading;
using System.Threading.Tasks;

namespace Iik
{
    /// <summary>The service refused a request (<see cref="Status"/> is null on the WebSocket), or could not be reached.</summary>
    public sealed class IikException : Exception
    {
        public readonly int? Status;
        public readonly string Code;

        public IikException(int? status, string code, string message)
            : base(status.HasValue ? status + " " + code + ": " + message : code + ": " + message)
        {
            Status = status;
            Code = code;
        }

        internal static IikException FromError(int? status, object errorBody, string fallback)
        {
            var body = errorBody as Dictionary<string, object>;
            var error = body != null && body.ContainsKey("error") ? body["error"] as Dictionary<string, object> : body;
            if (error != null && error.ContainsKey("code"))
                return new IikException(status, Convert.ToString(error["code"]), Convert.ToString(error["message"]));
            return new IikException(status, "http_error", fallback);
        }
    }

    /// <summary>Optional fields of a compute request; null means "not sent" (the server's default).</summary>
    public sealed class SolveOptions
    {
        public bool Refine;
        public double? Tolerance;
        public int? MaxIterations;
        /// <summary>Wanted limb-space rotation of the end-effector frame (the last chain joint's global rotation).</summary>
        public Quat? Orientation;
        public double? OrientationWeight;
        /// <summary>Limb-space point toward which the knee or elbow should lie (a pole target).</summary>
        public Vec3? Hint;
        public double? HintWeight;
        /// <summary>Your character's limb length: targets and answers are then in your units.</summary>
        public double? LimbLength;
        /// <summary>The dofs of your last answer for this limb: the answer is then tracked (smooth).</summary>
        public double[] Previous;
        /// <summary>
        /// The joint regions learned from the data: <see cref="SoftLimits"/> (the server's default) meets a target the
        /// limb can reach, leaving a region as little as it must (Solution.LimitExcessDeg says how much: a VR hand stays
        /// on the controller); <see cref="StrictLimits"/> stays inside and answers Reachable = false instead.
        /// </summary>
        public string Limits;

        public const string SoftLimits = "soft";
        public const string StrictLimits = "strict";

        internal static string CheckLimits(string limits)
        {
            if (limits == null || limits == SoftLimits || limits == StrictLimits) return limits;
            throw new ArgumentException("Limits must be \"soft\" or \"strict\" (or null for the server's default, \"soft\"), got '" + limits + "'");
        }

        internal void WriteTo(Dictionary<string, object> body)
        {
            if (Refine) body["refine"] = true;
            if (Tolerance.HasValue) body["tolerance"] = Tolerance.Value;
            if (MaxIterations.HasValue) body["max_iterations"] = (double)MaxIterations.Value;
            if (Orientation.HasValue) body["orientation"] = Orientation.Value.ToArray();
            if (OrientationWeight.HasValue) body["orientation_weight"] = OrientationWeight.Value;
            if (Hint.HasValue) body["hint"] = Hint.Value.ToArray();
            if (HintWeight.HasValue) body["hint_weight"] = HintWeight.Value;
            if (LimbLength.HasValue) body["limb_length"] = LimbLength.Value;
            if (Previous != null) body["previous"] = Previous;
            if (Limits != null) body["limits"] = CheckLimits(Limits);
        }
    }

    public sealed class JointAnswer
    {
        public string Name;
        public string[] Channels;
        public double[] RotationDeg;
        /// <summary>The joint's local rotation (relative to its parent joint's frame), model axes.</summary>
        public Quat Rotation;
    }

    /// <summary>One posture, the API's Solution object; <see cref="Raw"/> keeps every field.</summary>
    public sealed class Solution
    {
        public double[] Dofs;
        public JointAnswer[] Joints;
        /// <summary>Limb-space positions: each chain joint, then the end effector.</summary>
        public Vec3[] Positions;
        public Vec3 EndEffector;
        public double Error;
        public bool Reachable;
        public int? Neuron;
        public bool Refined;
        public int Iterations;
        /// <summary>The end-effector frame's limb-space rotation (null from servers before v1.1).</summary>
        public Quat? EndEffectorOrientation;
        public double? OrientationErrorDeg;
        public bool Tracked;
        /// <summary>The largest angle by which a joint lies outside its learned region (0 inside; see SolveOptions.Limits).</summary>
        public double LimitExcessDeg;
        public string[] Warnings = new string[0];
        public Dictionary<string, object> Raw;

        /// <summary>A Solution from its JSON object. A compact stream answer (asked with fields) holds only
        /// some fields: the others keep their defaults (null arrays, zeros, false).</summary>
        public static Solution FromJson(object value)
        {
            var d = value as Dictionary<string, object>;
            if (d == null) throw new IikJsonException("a Solution must be a JSON object");
            var s = new Solution { Raw = d };
            object v;
            if (d.TryGetValue("dofs", out v)) s.Dofs = Numbers(v);
            if (d.TryGetValue("joints", out v))
            {
                var joints = (List<object>)v;
                s.Joints = new JointAnswer[joints.Count];
                for (int i = 0; i < joints.Count; i++)
                {
                    var j = (Dictionary<string, object>)joints[i];
                    var channels = (List<object>)j["channels"];
                    s.Joints[i] = new JointAnswer
                    {
                        Name = (string)j["name"],
                        Channels = channels.ConvertAll(c => (string)c).ToArray(),
                        RotationDeg = Numbers(j["rotation_deg"]),
                        Rotation = ToQuat(j["quaternion_wxyz"]),
                    };
                }
            }
            if (d.TryGetValue("positions", out v))
            {
                var positions = (List<object>)v;
                s.Positions = new Vec3[positions.Count];
                for (int i = 0; i < positions.Count; i++) s.Positions[i] = ToVec3(positions[i]);
            }
            if (d.TryGetValue("end_effector", out v)) s.EndEffector = ToVec3(v);
            if (d.TryGetValue("error", out v)) s.Error = (double)v;
            if (d.TryGetValue("reachable", out v)) s.Reachable = (bool)v;
            if (d.TryGetValue("neuron", out v)) s.Neuron = v == null ? (int?)null : (int)(double)v;
            if (d.TryGetValue("refined", out v)) s.Refined = (bool)v;
            if (d.TryGetValue("iterations", out v)) s.Iterations = (int)(double)v;
            if (d.TryGetValue("end_effector_orientation_wxyz", out v) && v != null) s.EndEffectorOrientation = ToQuat(v);
            if (d.TryGetValue("orientation_error_deg", out v) && v != null) s.OrientationErrorDeg = (double)v;
            if (d.TryGetValue("tracked", out v) && v is bool) s.Tracked = (bool)v;
            if (d.TryGetValue("limit_excess_deg", out v) && v is double) s.LimitExcessDeg = (double)v;
            if (d.TryGetValue("warnings", out v) && v is List<object>) s.Warnings = ((List<object>)v).ConvertAll(w => Convert.ToString(w)).ToArray();
            return s;
        }

        internal static double[] Numbers(object value)
        {
            var list = (List<object>)value;
            var out_ = new double[list.Count];
            for (int i = 0; i < list.Count; i++) out_[i] = (double)list[i];
            return out_;
        }

        internal static Vec3 ToVec3(object value)
        {
            var n = Numbers(value);
            if (n.Length != 3) throw new IikJsonException("expected 3 numbers, got " + n.Length);
            return new Vec3(n[0], n[1], n[2]);
        }

        internal static Quat ToQuat(object value)
        {
            var n = Numbers(value);
            if (n.Length != 4) throw new IikJsonException("expected 4 numbers (w, x, y, z), got " + n.Length);
            return new Quat(n[0], n[1], n[2], n[3]);
        }
    }

    public sealed class IikClient : IDisposable
    {
        /// <summary>The longest Retry-After a retried request waits for.</summary>
        public static readonly TimeSpan RetryAfterMax = TimeSpan.FromSeconds(2);
        /// <summary>The wait before the retry when the server named none (or the connection failed).</summary>
        public static readonly TimeSpan RetryPause = TimeSpan.FromMilliseconds(50);

        readonly HttpClient http;
        readonly string apiKey;
        public readonly string BaseUrl;
        /// <summary>Send a request once more after a connection error or a retryable 503 (default true).</summary>
        public bool Retry = true;

        /// <param name="baseUrl">e.g. "http://127.0.0.1:8000" (scheme required).</param>
        /// <param name="apiKey">Sent as "Authorization: Bearer &lt;key&gt;" with every request; null: none.</param>
        public IikClient(string baseUrl, TimeSpan? timeout = null, string apiKey = null)
        {
            BaseUrl = CheckUrl(baseUrl);
            this.apiKey = CheckKey(apiKey);
            http = new HttpClient { Timeout = timeout ?? TimeSpan.FromSeconds(30) };
        }

        /// <summary>The key as given, or an ArgumentException that does not repeat it.</summary>
        internal static string CheckKey(string key)
        {
            if (key == null) return null;
            bool printable = key.Length > 0 && key.Trim() == key;
            foreach (char c in key) printable &= c >= ' ' && c <= '~';
            if (!printable) throw new ArgumentException("the API key must be printable ASCII without surrounding spaces");
            return key;
        }

        internal static string CheckUrl(string baseUrl)
        {
            Uri uri;
            if (baseUrl == null || !Uri.TryCreate(baseUrl.TrimEnd('/'), UriKind.Absolute, out uri) || (uri.Scheme != "http" && uri.Scheme != "https"))
                throw new ArgumentException("base URL must start with http:// or https:// (e.g. http://127.0.0.1:8000), got '" + baseUrl + "'");
            return baseUrl.TrimEnd('/');
        }

        internal static string ModelPath(string model)
        {
            var parts = (model ?? "").Split('/');
            if (parts.Length != 2 || parts[0].Length == 0 || parts[1].Length == 0)
                throw new ArgumentException("model id must be SKELETON/LIMB (e.g. cmu/right_leg), got '" + model + "'");
            return "/v1/models/" + Uri.EscapeDataString(parts[0]) + "/" + Uri.EscapeDataString(parts[1]);
        }

        public async Task<List<Dictionary<string, object>>> ModelsAsync(CancellationToken cancel = default(CancellationToken))
        {
            var body = (Dictionary<string, object>)await SendAsync(HttpMethod.Get, "/v1/models", null, cancel);
            return ((List<object>)body["models"]).ConvertAll(m => (Dictionary<string, object>)m);
        }

        /// <summary>The model detail: joints, channels, DOF ranges, limb length, training.</summary>
        public async Task<Dictionary<string, object>> ModelAsync(string model, CancellationToken cancel = default(CancellationToken))
        {
            return (Dictionary<string, object>)await SendAsync(HttpMethod.Get, ModelPath(model), null, cancel);
        }

        /// <summary>What limb space is for the model: origin, frame, rest positions, units and axes of its data.</summary>
        public async Task<Dictionary<string, object>> SpaceAsync(string model, CancellationToken cancel = default(CancellationToken))
        {
            return (Dictionary<string, object>)await SendAsync(HttpMethod.Get, ModelPath(model) + "/space", null, cancel);
        }

        public async Task<Solution> SolveAsync(string model, Vec3 target, SolveOptions options = null, CancellationToken cancel = default(CancellationToken))
        {
            var body = new Dictionary<string, object> { { "target", target.ToArray() } };
            if (options != null) options.WriteTo(body);
            return Solution.FromJson(await SendAsync(HttpMethod.Post, ModelPath(model) + "/solve", body, cancel));
        }

        /// <summary>
        /// Many targets at once; <paramref name="sequence"/>: they are consecutive frames of one motion (one track).
        /// <paramref name="orientations"/> and <paramref name="hints"/> hold one entry per target (null entries allowed).
        /// </summary>
        public async Task<List<Solution>> SolveBatchAsync(string model, IList<Vec3> targets, SolveOptions options = null,
                                                          bool sequence = false, IList<Quat?> orientations = null, IList<Vec3?> hints = null,
                                                          CancellationToken cancel = default(CancellationToken))
        {
            var list = new List<object>();
            foreach (var t in targets) list.Add(t.ToArray());
            var body = new Dictionary<string, object> { { "targets", list } };
            if (options != null)
            {
                if (options.Orientation.HasValue || options.Hint.HasValue)
                    throw new ArgumentException("a batch takes one orientation or hint per target: pass the orientations or hints lists, not SolveOptions.Orientation or Hint");
                options.WriteTo(body);
            }
            if (orientations != null) body["orientations"] = PerTarget(orientations, targets.Count, "orientations", q => q.Value.ToArray());
            if (hints != null) body["hints"] = PerTarget(hints, targets.Count, "hints", h => h.Value.ToArray());
            if (sequence) body["sequence"] = true;
            var answer = (Dictionary<string, object>)await SendAsync(HttpMethod.Post, ModelPath(model) + "/solve/batch", body, cancel);
            return ((List<object>)answer["solutions"]).ConvertAll(Solution.FromJson);
        }

        public async Task<List<Solution>> CandidatesAsync(string model, Vec3 target, int maxCandidates = 8, double? maxDistance = null,
                                                          SolveOptions options = null, CancellationToken cancel = default(CancellationToken))
        {
            var body = new Dictionary<string, object> { { "target", target.ToArray() }, { "max_candidates", (double)maxCandidates } };
            if (maxDistance.HasValue) body["max_distance"] = maxDistance.Value;
            if (options != null) options.WriteTo(body);
            body.Remove("refine");
            var answer = (Dictionary<string, object>)await SendAsync(HttpMethod.Post, ModelPath(model) + "/candidates", body, cancel);
            return ((List<object>)answer["candidates"]).ConvertAll(Solution.FromJson);
        }

        /// <summary>Refinement started from the given posture (e.g. the previous frame's dofs).</summary>
        public async Task<Solution> RefineAsync(string model, Vec3 target, double[] dofs, SolveOptions options = null,
                                                CancellationToken cancel = default(CancellationToken))
        {
            var body = new Dictionary<string, object> { { "target", target.ToArray() }, { "dofs", dofs } };
            if (options != null) options.WriteTo(body);
            body.Remove("refine");
            return Solution.FromJson(await SendAsync(HttpMethod.Post, ModelPath(model) + "/refine", body, cancel));
        }

        static List<object> PerTarget<T>(IList<T?> items, int count, string name, Func<T?, double[]> convert) where T : struct
        {
            if (items.Count != count)
                throw new ArgumentException(name + " must hold one entry per target: " + count + " targets, " + items.Count + " " + name);
            var out_ = new List<object>();
            foreach (var item in items) out_.Add(item.HasValue ? convert(item) : null);
            return out_;
        }

        async Task<object> SendAsync(HttpMethod method, string path, Dictionary<string, object> body, CancellationToken cancel)
        {
            string json = body != null ? IikJson.Write(body) : null;
            for (bool last = !Retry; ; last = true)
            {
                // A message is sent once: each attempt needs its own.
                var request = new HttpRequestMessage(method, BaseUrl + path);
                if (json != null) request.Content = new StringContent(json, Encoding.UTF8, "application/json");
                if (apiKey != null) request.Headers.TryAddWithoutValidation("Authorization", "Bearer " + apiKey);
                HttpResponseMessage response;
                try
                {
                    response = await http.SendAsync(request, cancel).ConfigureAwait(false);
                }
                catch (HttpRequestException err)
                {
                    if (!last)
                    {
                        await Task.Delay(RetryPause, cancel).ConfigureAwait(false);
                        continue;
                    }
                    throw new IikException(null, "connection_error", "cannot reach " + BaseUrl + ": " + err.Message);
                }
                using (response)
                {
                    string text = await response.Content.ReadAsStringAsync().ConfigureAwait(false);
                    object parsed = null;
                    try { parsed = IikJson.Parse(text); } catch (IikJsonException) { }
                    int status = (int)response.StatusCode;
                    TimeSpan? wait = last ? null : RetryWait(status, response.Headers.RetryAfter, parsed);
                    if (wait.HasValue)
                    {
                        await Task.Delay(wait.Value, cancel).ConfigureAwait(false);
                        continue;
                    }
                    if (status >= 400) throw IikException.FromError(status, parsed, "HTTP " + status.ToString(CultureInfo.InvariantCulture));
                    if (parsed == null) throw new IikException(status, "invalid_answer", "the server's answer is not JSON");
                    return parsed;
                }
            }
        }

        /// <summary>How long to wait before sending a request again after this answer; null: not again.</summary>
        static TimeSpan? RetryWait(int status, RetryConditionHeaderValue retryAfter, object parsed)
        {
            if (status != 503) return null;
            var body = parsed as Dictionary<string, object>;
            var error = body != null && body.ContainsKey("error") ? body["error"] as Dictionary<string, object> : null;
            if (error != null && error.ContainsKey("code") && Convert.ToString(error["code"]) == "deadline_exceeded")
                return null;  // the computation itself is too long: the same request would run out again
            if (retryAfter == null) return RetryPause;
            TimeSpan wait = retryAfter.Delta ?? (retryAfter.Date.HasValue ? retryAfter.Date.Value - DateTimeOffset.UtcNow : RetryPause);
            if (wait > RetryAfterMax) return null;  // longer than a call should block: the 503 is the caller's to handle
            return wait < TimeSpan.Zero ? TimeSpan.Zero : wait;
        }

        public void Dispose() { http.Dispose(); }
    }
}
