// The 3-D view: camera, orbit controls, ground grid, limb-space axes, the limb, its ghosts,
// the target, the reach cloud and a clip's captured limb and path. Everything is in limb space,
// in the model's units; three.js's Y axis is limb space's Y axis.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { CSS2DObject, CSS2DRenderer } from "three/addons/renderers/CSS2DRenderer.js";
import { afterFrame, frameInterval, noteFrame } from "./frames.js";

const COLORS = {
  limb: 0x2f6fdf, joint: 0x1d3f7a, effector: 0xf2a900, target: 0xe0343a, hint: 0x8a3fd1,
  ghost: 0x6c7a89, picked: 0x1a9e5a, captured: 0x6f7f8f, reach: 0x4a90c2, path: 0xb0b0b0,
};

// A figure of a limb: a sphere per joint and a cylinder per bone, rebuilt in place per answer.
class LimbFigure {
  constructor(scene, { color, opacity = 1, radius }) {
    this.group = new THREE.Group();
    this.radius = radius;
    const transparent = opacity < 1;
    this.boneMaterial = new THREE.MeshStandardMaterial({ color, transparent, opacity, roughness: 0.6 });
    this.jointMaterial = new THREE.MeshStandardMaterial({
      color: transparent ? color : COLORS.joint, transparent, opacity, roughness: 0.5 });
    this.effectorMaterial = new THREE.MeshStandardMaterial({
      color: transparent ? color : COLORS.effector, transparent, opacity, roughness: 0.4 });
    this.joints = [];
    this.bones = [];
    this.positions = null;
    scene.add(this.group);
  }

  set(positions) {
    this._ensure(positions.length);
    for (let i = 0; i < positions.length; i++) this.joints[i].position.fromArray(positions[i]);
    for (let i = 0; i < positions.length - 1; i++) this._placeBone(this.bones[i], positions[i], positions[i + 1]);
    this.positions = positions;
    this.group.visible = true;
  }

  // The positions as drawn: read back from the scene's meshes, not from the answer.
  drawn() {
    if (!this.group.visible || !this.positions) return null;
    return this.joints.slice(0, this.positions.length).map((m) => m.position.toArray());
  }

  hide() { this.group.visible = false; }  // CSS2D labels in the group hide with it

  dispose(scene) {
    scene.remove(this.group);
    for (const m of [...this.joints, ...this.bones]) m.geometry.dispose();
    for (const mat of [this.boneMaterial, this.jointMaterial, this.effectorMaterial]) mat.dispose();
  }

  _ensure(n) {
    while (this.joints.length < n) {
      const last = this.joints.length === n - 1;
      const r = this.radius * (last ? 1.2 : 1.0);
      const sphere = new THREE.Mesh(new THREE.SphereGeometry(r, 20, 14), this.jointMaterial);
      this.joints.push(sphere);
      this.group.add(sphere);
    }
    // The end effector is always the last sphere: recolour whichever is last now.
    this.joints.forEach((m, i) => { m.material = i === n - 1 ? this.effectorMaterial : this.jointMaterial; m.visible = i < n; });
    while (this.bones.length < n - 1) {
      const bone = new THREE.Mesh(new THREE.CylinderGeometry(this.radius * 0.55, this.radius * 0.55, 1, 14), this.boneMaterial);
      this.bones.push(bone);
      this.group.add(bone);
    }
    this.bones.forEach((m, i) => { m.visible = i < n - 1; });
  }

  _placeBone(mesh, a, b) {
    const start = new THREE.Vector3().fromArray(a);
    const dir = new THREE.Vector3().fromArray(b).sub(start);
    const length = dir.length();
    mesh.scale.set(1, Math.max(length, 1e-9), 1);
    mesh.position.copy(start).addScaledVector(dir, 0.5);
    if (length > 0) mesh.quaternion.setFromUnitVectors(new THREE.Vector3(0, 1, 0), dir.divideScalar(length));
  }
}

// Adaptive resolution. While the user drags, orbits or a clip plays, a frame that holds the
// page's thread longer than this share of the display's frame interval (measured at full
// resolution) is drawn at MOTION_SCALE of the full pixel ratio, a quarter of the pixels; at rest
// it is drawn at full resolution again. On a software rasteriser the frame's cost falls with the
// pixel count (docs/viewer.md); with a GPU the frames stay under budget and at full resolution.
const FRAME_BUDGET_SHARE = 0.4;
const MOTION_SCALE = 0.5;
const KEPT_COSTS = 15;  // the full-resolution frames whose median decides
const MIN_COSTS = 3;    // fewer: full resolution, and the frames drawn are measured

// True when WebGL runs on a CPU rasteriser (SwiftShader, llvmpipe): no GPU to spare.
function softwareRenderer() {
  const gl = document.createElement("canvas").getContext("webgl2");
  if (!gl) return false;
  const info = gl.getExtension("WEBGL_debug_renderer_info");
  const name = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
  const lose = gl.getExtension("WEBGL_lose_context");
  if (lose) lose.loseContext();
  return /swiftshader|llvmpipe|softpipe|software/i.test(name);
}

// 1, 2 or 5 times a power of ten, near `x`: the grid's cell size.
export function niceStep(x) {
  const p = Math.pow(10, Math.floor(Math.log10(x)));
  const m = x / p;
  return (m < 1.5 ? 1 : m < 3.5 ? 2 : m < 7.5 ? 5 : 10) * p;
}

export class LimbScene {
  constructor(container) {
    this.container = container;
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0xf6f7f9);
    this.camera = new THREE.PerspectiveCamera(40, 1, 0.01, 1000);
    // Multisampling costs a software renderer (no GPU) most of a frame: measured in headless
    // Chromium on SwiftShader, the solve round trip shown went from 23 ms to 10 ms without it.
    this.software = softwareRenderer();
    this.renderer = new THREE.WebGLRenderer({ antialias: !this.software });
    // Likewise a high-density screen's extra pixels: one drawing-buffer pixel per CSS pixel there.
    this.fullRatio = this.software ? 1 : window.devicePixelRatio || 1;
    this.renderer.setPixelRatio(this.fullRatio);
    this.motionScale = MOTION_SCALE;
    this.frameBudget = null;    // ms; null: FRAME_BUDGET_SHARE of the display's frame interval
    this.fullCosts = [];        // frame costs (ms) at full resolution, the newest last
    this.interactions = new Set();  // what is moving now: "drag", "orbit", "clip"
    container.appendChild(this.renderer.domElement);
    this.labels = new CSS2DRenderer();
    this.labels.domElement.className = "labels";
    container.appendChild(this.labels.domElement);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.enableDamping = false;
    this.controls.addEventListener("change", () => { this.labelsMoved = true; this.requestRender(); });
    this.controls.addEventListener("start", () => this.setInteracting("orbit", true));
    this.controls.addEventListener("end", () => this.setInteracting("orbit", false));
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x8894a0, 2.2));
    const sun = new THREE.DirectionalLight(0xffffff, 1.6);
    sun.position.set(3, 5, 4);
    this.scene.add(sun);
    this.world = new THREE.Group();  // everything that depends on the model
    this.scene.add(this.world);
    this.ghosts = [];
    this.renderPending = false;
    this.lastRender = 0;
    // The labels are page elements: placed again only when the camera or the labels changed,
    // not for every answer (the limb moves, the labels do not).
    this.labelsMoved = true;
    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
  }

  // Rebuild the model-dependent scene for a limb of length `L`.
  setModel(L) {
    this.clearGhosts();
    this.labelsMoved = true;
    for (const child of [...this.world.children]) this.world.remove(child);
    this.L = L;
    const step = niceStep(L / 5);
    const cells = Math.ceil((2.4 * L) / step);
    const grid = new THREE.GridHelper(cells * step, cells, 0x9aa4ae, 0xd3d8dd);
    grid.position.y = -Math.ceil(L / step) * step;  // the ground: one limb length below the origin, on a grid line
    this.world.add(grid);
    this.gridStep = step;
    const axes = new THREE.AxesHelper(0.35 * L);
    this.world.add(axes);
    for (const [name, v] of [["x", [1, 0, 0]], ["y", [0, 1, 0]], ["z", [0, 0, 1]]]) {
      const label = this._label(name, "axis-label");
      label.position.fromArray(v).multiplyScalar(0.4 * L);
      this.world.add(label);
    }
    const originLabel = this._label("origin (first joint)", "origin-label");
    originLabel.position.set(0, 0.06 * L, 0);
    this.world.add(originLabel);
    const radius = 0.022 * L;
    if (this.limb) this.limb.dispose(this.world);
    if (this.captured) this.captured.dispose(this.world);
    this.limb = new LimbFigure(this.world, { color: COLORS.limb, radius });
    this.captured = new LimbFigure(this.world, { color: COLORS.captured, opacity: 0.5, radius: radius * 0.9 });
    // The captured limb stands beside the answer (drawn over it, a close answer would hide it).
    this.captured.group.position.set(-1.0 * L, 0, 0);
    const capturedLabel = this._label("captured", "origin-label");
    capturedLabel.position.set(0, 0.06 * L, 0);
    this.captured.group.add(capturedLabel);
    this.capturedLabel = capturedLabel;
    this.limb.hide();
    this.captured.hide();
    this.target = new THREE.Mesh(new THREE.SphereGeometry(0.045 * L, 24, 16),
      new THREE.MeshStandardMaterial({ color: COLORS.target, roughness: 0.35 }));
    this.world.add(this.target);
    this.hint = new THREE.Mesh(new THREE.OctahedronGeometry(0.035 * L),
      new THREE.MeshStandardMaterial({ color: COLORS.hint }));
    this.hint.visible = false;
    this.world.add(this.hint);
    this.reach = null;
    this.path = null;
    this.camera.near = L / 200;
    this.camera.far = L * 200;
    this.camera.updateProjectionMatrix();
    this.controls.target.set(0, -0.45 * L, 0);
    this.camera.position.set(1.9 * L, 0.5 * L, 2.3 * L);
    this.controls.update();
    this.requestRender();
  }

  setTarget(p, render = true) {
    this.target.position.fromArray(p);
    if (render) this.requestRender();
  }
  targetPosition() { return this.target.position.toArray(); }

  setHint(p) {
    this.hint.visible = !!p;
    if (p) this.hint.position.fromArray(p);
    this.requestRender();
  }

  setLimb(positions) { this.limb.set(positions); }

  setCaptured(positions) {
    if (!positions !== !this.captured.group.visible) this.labelsMoved = true;  // its label shows or hides
    if (positions) this.captured.set(positions); else this.captured.hide();
  }

  // The targets the limb can reach, as faint points.
  setReach(points) {
    if (this.reach) this.world.remove(this.reach);
    const geometry = new THREE.BufferGeometry().setFromPoints(points.map((p) => new THREE.Vector3().fromArray(p)));
    const material = new THREE.PointsMaterial({ color: COLORS.reach, size: 0.02 * this.L, transparent: true, opacity: 0.3, depthWrite: false });
    this.reach = new THREE.Points(geometry, material);
    this.world.add(this.reach);
    this.requestRender();
  }

  setPath(points) {
    if (this.path) this.world.remove(this.path);
    this.path = null;
    if (!points) return;
    const geometry = new THREE.BufferGeometry().setFromPoints(points.map((p) => new THREE.Vector3().fromArray(p)));
    this.path = new THREE.Line(geometry, new THREE.LineBasicMaterial({ color: COLORS.path }));
    this.world.add(this.path);
  }

  // Candidates as translucent limbs, each labelled with its end-effector error; `onPick(i)`.
  setGhosts(solutions, units, onPick) {
    this.clearGhosts();
    this.labelsMoved = true;
    solutions.forEach((s, i) => {
      const figure = new LimbFigure(this.world, { color: COLORS.ghost, opacity: 0.3, radius: 0.018 * this.L });
      figure.set(s.positions);
      const label = this._label(`#${i + 1} · error ${formatNumber(s.error)}${units}`, "ghost-label");
      label.element.dataset.candidate = String(i);
      label.element.addEventListener("pointerdown", (e) => { e.stopPropagation(); onPick(i); });
      // At the first inner joint (knee, elbow): candidates differ there, their end effectors
      // all sit on the target.
      label.position.fromArray(s.positions[Math.min(1, s.positions.length - 1)]);
      label.center.set(-0.15, 0.5);
      this.world.add(label);
      this.ghosts.push({ figure, label });
    });
    this.requestRender();
  }

  markPicked(index) {
    this.ghosts.forEach((g, i) => {
      g.label.element.classList.toggle("picked", i === index);
      g.figure.boneMaterial.color.setHex(i === index ? COLORS.picked : COLORS.ghost);
    });
    this.requestRender();
  }

  clearGhosts() {
    for (const g of this.ghosts) {
      g.figure.dispose(this.world);
      this.world.remove(g.label);
      g.label.element.remove();
    }
    this.ghosts = [];
    this.labelsMoved = true;
  }

  drawnGhosts() { return this.ghosts.map((g) => g.figure.drawn()); }

  // Screen (client) coordinates of a limb-space point.
  toScreen(p) {
    const v = new THREE.Vector3().fromArray(p).project(this.camera);
    const rect = this.renderer.domElement.getBoundingClientRect();
    return { x: rect.left + (v.x + 1) / 2 * rect.width, y: rect.top + (1 - v.y) / 2 * rect.height };
  }

  // The ray under a pointer event, for picking and dragging.
  rayAt(event) {
    const rect = this.renderer.domElement.getBoundingClientRect();
    const ndc = new THREE.Vector2(((event.clientX - rect.left) / rect.width) * 2 - 1, -((event.clientY - rect.top) / rect.height) * 2 + 1);
    const raycaster = new THREE.Raycaster();
    raycaster.setFromCamera(ndc, this.camera);
    return raycaster;
  }

  cameraDirection() { return this.camera.getWorldDirection(new THREE.Vector3()); }

  requestRender() {
    if (this.renderPending) return;
    this.renderPending = true;
    requestAnimationFrame((time) => { noteFrame(time); if (this.renderPending) this.render(); });
  }

  // `what` ("drag", "orbit", "clip") starts or stops moving. When the last one stops, the scene
  // is drawn again at full resolution.
  setInteracting(what, on) {
    const was = this.interactions.size > 0;
    if (on) this.interactions.add(what); else this.interactions.delete(what);
    if (was && !this.interactions.size && this.renderer.getPixelRatio() !== this.fullRatio) this.requestRender();
  }

  // The median cost of the last full-resolution frames, null before MIN_COSTS of them. A page
  // draws only a few frames while it loads (and those are heavier than a drag's), so the first
  // drag's first frames are drawn at full resolution and measured before anything is decided.
  fullFrameCost() {
    if (this.fullCosts.length < MIN_COSTS) return null;
    const s = [...this.fullCosts].sort((a, b) => a - b);
    return s[Math.floor(s.length / 2)];
  }

  budget() { return this.frameBudget ?? FRAME_BUDGET_SHARE * frameInterval(); }

  // The pixel ratio the next frame is drawn at, and why (kept in `decided`).
  wantedRatio() {
    const cost = this.fullFrameCost();
    const budget = this.budget();
    const slow = cost !== null && cost > budget;
    const ratio = this.interactions.size && slow ? this.fullRatio * this.motionScale : this.fullRatio;
    this.decided = { cost, budget, moving: this.interactions.size > 0, ratio };
    return ratio;
  }

  // Draw now; everything else asks for a frame with requestRender.
  render() {
    const started = performance.now();
    this.renderPending = false;
    const ratio = this.wantedRatio();
    // setPixelRatio resizes the drawing buffer (the CSS size stays): only when it changes.
    if (ratio !== this.renderer.getPixelRatio()) this.renderer.setPixelRatio(ratio);
    const before = this._uploads();
    const labelled = this.labelsMoved;
    this.renderer.render(this.scene, this.camera);
    // The frame's cost: from here to the frame handed over (its commit included), as a drag's
    // or a clip's frames cost. Only full-resolution frames count, else a lowered resolution
    // would argue for its own end; not those that compiled a shader, sent a new geometry to
    // the GPU or placed the labels (one-offs of loading a model or moving the camera).
    if (ratio === this.fullRatio && !labelled && this._uploads() === before) {
      afterFrame(() => {
        this.fullCosts.push(performance.now() - started);
        if (this.fullCosts.length > KEPT_COSTS) this.fullCosts.shift();
      });
    }
    if (this.labelsMoved) {
      this.labelsMoved = false;
      this.labels.render(this.scene, this.camera);
      if (this.ghosts.length > 1) this._separateLabels();
    }
    this.lastRender = performance.now();
    if (this.onRender) this.onRender(started, this.lastRender, ratio / this.fullRatio);
  }

  // Shaders compiled and geometries sent to the GPU so far: a frame that adds some is a one-off.
  _uploads() {
    const { programs, memory } = this.renderer.info;
    return `${programs.length} ${memory.geometries} ${memory.textures}`;
  }

  // Candidates' inner joints are often close on screen: push overlapping labels down, in order
  // of their height, so each stays readable and clickable next to its own joint.
  _separateLabels() {
    const items = this.ghosts.map((g) => g.label.element).filter((el) => el.style.display !== "none");
    for (const el of items) el.style.marginTop = "0px";
    const boxes = items.map((el) => ({ el, r: el.getBoundingClientRect() })).sort((a, b) => a.r.top - b.r.top);
    const placed = [];
    for (const box of boxes) {
      let shift = 0;
      for (const p of placed) {
        const overlapX = box.r.left < p.right && p.left < box.r.right;
        if (overlapX && box.r.top + shift < p.bottom + 1) shift = p.bottom + 1 - box.r.top;
      }
      box.el.style.marginTop = `${shift}px`;
      placed.push({ left: box.r.left, right: box.r.right, bottom: box.r.bottom + shift });
    }
  }

  resize() {
    const w = Math.max(this.container.clientWidth, 1);
    const h = Math.max(this.container.clientHeight, 1);
    this.renderer.setSize(w, h, false);
    this.renderer.domElement.style.width = "100%";
    this.renderer.domElement.style.height = "100%";
    this.labels.setSize(w, h);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.labelsMoved = true;
    this.requestRender();
  }

  _label(text, className) {
    const el = document.createElement("div");
    el.className = className;
    el.textContent = text;
    return new CSS2DObject(el);
  }
}

export function formatNumber(x) {
  if (x === null || x === undefined) return "—";
  if (x === 0) return "0";
  const a = Math.abs(x);
  return a >= 1000 || a < 0.001 ? x.toExponential(2) : x.toPrecision(3);
}

export { THREE };
