// A small live plot: the largest joint rotation change from one streamed frame to the next, in
// degrees. The previous run stays drawn in grey, so stateless and tracked streaming of the same
// clip can be compared one after the other.

export class ChangePlot {
  constructor(canvas, legend) {
    this.canvas = canvas;
    this.legend = legend;
    this.current = { label: "", values: [] };
    this.previous = null;
  }

  start(label) {
    if (this.current.values.length) this.previous = this.current;
    this.current = { label, values: [] };
    this.draw();
  }

  push(value) { this.current.values.push(value); }

  get points() { return this.current.values.length; }

  draw() {
    const { canvas } = this;
    const ratio = window.devicePixelRatio || 1;
    const w = canvas.clientWidth, h = canvas.clientHeight;
    if (canvas.width !== Math.round(w * ratio)) { canvas.width = Math.round(w * ratio); canvas.height = Math.round(h * ratio); }
    const g = canvas.getContext("2d");
    g.setTransform(ratio, 0, 0, ratio, 0, 0);
    g.clearRect(0, 0, w, h);
    const series = [this.previous, this.current].filter((s) => s && s.values.length);
    const top = Math.max(1, ...series.map((s) => Math.max(...s.values)));
    g.strokeStyle = "#d3d8dd";
    g.lineWidth = 1;
    g.beginPath(); g.moveTo(0, h - 0.5); g.lineTo(w, h - 0.5); g.stroke();
    g.fillStyle = "#5b6670";
    g.font = "11px system-ui, sans-serif";
    g.fillText(`${top.toFixed(1)}°`, 3, 11);
    // The x axis spans the frames streamed so far (at least a second's worth at 60 fps).
    const n = Math.max(60, ...series.map((s) => s.values.length));
    const line = (values, color) => {
      g.strokeStyle = color;
      g.beginPath();
      values.forEach((v, i) => {
        const x = (i / Math.max(n - 1, 1)) * w;
        const y = h - Math.min(v / top, 1) * (h - 14);
        if (i === 0) g.moveTo(x, y); else g.lineTo(x, y);
      });
      g.stroke();
    };
    if (this.previous) line(this.previous.values, "#b8bec5");
    line(this.current.values, "#2f6fdf");
    const max = (s) => (s && s.values.length ? Math.max(...s.values).toFixed(1) + "°" : "—");
    this.legend.textContent = `${this.current.label}: max ${max(this.current)}` +
      (this.previous ? ` · grey, ${this.previous.label}: max ${max(this.previous)}` : "");
  }
}

// The largest angle, over the joints, between two answers' local joint rotations (degrees).
export function largestRotationChange(a, b) {
  let largest = 0;
  for (let j = 0; j < a.joints.length; j++) {
    const p = a.joints[j].quaternion_wxyz, q = b.joints[j].quaternion_wxyz;
    const dot = Math.abs(p[0] * q[0] + p[1] * q[1] + p[2] * q[2] + p[3] * q[3]);
    largest = Math.max(largest, (2 * Math.acos(Math.min(1, dot)) * 180) / Math.PI);
  }
  return largest;
}
