// The 3-D view: the vehicles with their attitude, their trails, the graph's edges and the desired
// formation drawn where the formation is now; orbit/zoom/pan, a top-down map toggle and a camera
// that follows the formation (the paper's reference climbs 1 m/s, so a fixed camera loses it).
//
// Frames. The service speaks NED (x north, y east, z down) and body FRD; three.js is y-up and
// right-handed. The mapping used everywhere here is
//
//     three.x =  east  =  ned.y
//     three.y =  up    = −ned.z
//     three.z =  south = −ned.x
//
// i.e. v_three = M · v_ned with M = [[0,1,0],[0,0,−1],[−1,0,0]], det M = +1: a proper rotation,
// so a rotation R (body → NED) becomes M R Mᵀ, and the quaternion's vector part transforms like
// any vector: q_three = (w, M·(x, y, z)) = (w, y, −z, −x). The vehicle mesh is built as M·b for
// body FRD points b (nose −z, right +x, top +y), so that with that quaternion it lands on
// M R b, the NED attitude drawn in three's frame. Seen from above (top-down), north is up and
// east is right, as on a map.
//
// Rendering is on demand (a snapshot, a camera move, a resize), not a 60 fps loop: in software
// WebGL on a small machine a free-running loop would take CPU from the control service itself.

import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { colourOf } from './palette.js';

const TRAIL_POINTS = 1200; // 60 s at 20 Hz
const TRAIL_MIN_STEP_M = 0.03; // skip points closer than this: a hovering vehicle keeps its history

/** NED vector (array) → three.js Vector3. */
export function nedToThree(v, out = new THREE.Vector3()) {
  return out.set(v[1], -v[2], -v[0]);
}

/** q_wxyz body→NED → three.js Quaternion of the same rotation in three's frame. */
export function quatNedToThree(q, out = new THREE.Quaternion()) {
  return out.set(q[2], -q[3], -q[1], q[0]).normalize();
}

const finite3 = (v) => Array.isArray(v) && v.length === 3 && v.every((x) => typeof x === 'number' && Number.isFinite(x));

/** Body FRD point → the mesh's local three.js coordinates (M·b). */
const frd = (x, y, z) => new THREE.Vector3(y, -z, -x);

function quadMesh(colour) {
  // A small X quadrotor, about 1 m across: big enough to read from 20 m, small beside the 4 m
  // spacing of the paper's square.
  const g = new THREE.Group();
  const body = new THREE.MeshStandardMaterial({ color: colour, roughness: 0.5, metalness: 0.1 });
  const dark = new THREE.MeshStandardMaterial({ color: 0x2a3240, roughness: 0.8 });
  const core = new THREE.Mesh(new THREE.BoxGeometry(0.28, 0.12, 0.28), body);
  g.add(core);
  const armLen = 0.5;
  for (const [sx, sy] of [[1, 1], [1, -1], [-1, 1], [-1, -1]]) {
    const tip = frd(sx * armLen / Math.SQRT2, sy * armLen / Math.SQRT2, 0);
    const arm = new THREE.Mesh(new THREE.BoxGeometry(0.05, 0.04, armLen), dark);
    arm.position.copy(tip).multiplyScalar(0.5);
    arm.lookAt(tip); // the box's length is along its local z
    g.add(arm);
    // Rotor discs lie in the body x-y plane: their axis is body z, three's local y.
    const rotor = new THREE.Mesh(
      new THREE.CylinderGeometry(0.17, 0.17, 0.015, 20),
      new THREE.MeshStandardMaterial({ color: sx > 0 ? colour : 0x8894a8, transparent: true, opacity: 0.75 }),
    );
    rotor.position.copy(tip).add(frd(0, 0, -0.04));
    g.add(rotor);
  }
  // The nose: a cone along body +x (three's local −z), so that heading is readable.
  const nose = new THREE.Mesh(new THREE.ConeGeometry(0.07, 0.25, 12), body);
  nose.rotation.x = -Math.PI / 2;
  nose.position.copy(frd(0.3, 0, 0));
  g.add(nose);
  // Thrust axis: body −z (up for a level vehicle), shows the tilt at a glance.
  const up = new THREE.ArrowHelper(frd(0, 0, -1), new THREE.Vector3(), 0.7, colour, 0.14, 0.08);
  g.add(up);
  return g;
}

function textSprite(text, colour) {
  const c = document.createElement('canvas');
  c.width = 256; c.height = 64;
  const ctx = c.getContext('2d');
  ctx.font = 'bold 40px system-ui, sans-serif';
  ctx.textAlign = 'center';
  ctx.textBaseline = 'middle';
  ctx.lineWidth = 8;
  ctx.strokeStyle = 'rgba(10,13,18,0.85)';
  ctx.strokeText(text, 128, 34);
  ctx.fillStyle = colour;
  ctx.fillText(text, 128, 34);
  const tex = new THREE.CanvasTexture(c);
  tex.colorSpace = THREE.SRGBColorSpace;
  const s = new THREE.Sprite(new THREE.SpriteMaterial({ map: tex, depthTest: false, transparent: true }));
  s.scale.set(2.0, 0.5, 1);
  s.renderOrder = 10;
  return s;
}

class Trail {
  constructor(colour) {
    this.pos = new Float32Array(TRAIL_POINTS * 3);
    this.n = 0;
    this.geom = new THREE.BufferGeometry();
    this.attr = new THREE.BufferAttribute(this.pos, 3);
    this.attr.setUsage(THREE.DynamicDrawUsage);
    this.geom.setAttribute('position', this.attr);
    this.geom.setDrawRange(0, 0);
    this.line = new THREE.Line(this.geom, new THREE.LineBasicMaterial({ color: colour, transparent: true, opacity: 0.55 }));
    this.line.frustumCulled = false; // its bounding sphere would go stale as it grows
  }

  push(v) {
    if (this.n > 0) {
      const i = (this.n - 1) * 3;
      const dx = v.x - this.pos[i], dy = v.y - this.pos[i + 1], dz = v.z - this.pos[i + 2];
      if (dx * dx + dy * dy + dz * dz < TRAIL_MIN_STEP_M * TRAIL_MIN_STEP_M) return;
    }
    if (this.n === TRAIL_POINTS) {
      this.pos.copyWithin(0, 3); // drop the oldest point
      this.n--;
    }
    this.pos.set([v.x, v.y, v.z], this.n * 3);
    this.n++;
    this.geom.setDrawRange(0, this.n);
    this.attr.needsUpdate = true;
  }

  clear() { this.n = 0; this.geom.setDrawRange(0, 0); }
}

/** Line segments rewritten every snapshot in place: a new BufferAttribute per frame would leave
 *  its GPU buffer behind each time. Grows (and disposes the old buffers) only when it must. */
class Segments {
  constructor(material) {
    this.object = new THREE.LineSegments(new THREE.BufferGeometry(), material);
    this.object.frustumCulled = false;
    this.dashed = material.isLineDashedMaterial;
    this._allocate(16);
  }

  _allocate(vertices) {
    this.capacity = vertices;
    this.object.geometry.dispose();
    const g = new THREE.BufferGeometry();
    g.setAttribute('position', new THREE.BufferAttribute(new Float32Array(vertices * 3), 3).setUsage(THREE.DynamicDrawUsage));
    if (this.dashed) g.setAttribute('lineDistance', new THREE.BufferAttribute(new Float32Array(vertices), 1).setUsage(THREE.DynamicDrawUsage));
    g.setDrawRange(0, 0);
    this.object.geometry = g;
  }

  set(coords) {
    const n = coords.length / 3; // vertices, two per segment
    if (n > this.capacity) this._allocate(2 * n);
    const g = this.object.geometry;
    g.attributes.position.array.set(coords);
    g.attributes.position.needsUpdate = true;
    if (this.dashed) {
      // Dashes start anew on each segment: 0 at its start, its length at its end.
      const d = g.attributes.lineDistance.array;
      for (let i = 0; i < n; i += 2) {
        const j = i * 3;
        d[i] = 0;
        d[i + 1] = Math.hypot(coords[j + 3] - coords[j], coords[j + 4] - coords[j + 1], coords[j + 5] - coords[j + 2]);
      }
      g.attributes.lineDistance.needsUpdate = true;
    }
    g.setDrawRange(0, n);
  }
}

const SOFTWARE_RENDERER = /swiftshader|llvmpipe|softpipe|software/i;
const SOFTWARE_FPS = 10;

/** The WebGL renderer's name (e.g. "ANGLE (Google, Vulkan 1.3.0 (SwiftShader Device …))"), from
 *  a throwaway context; '' when WebGL or the name is unavailable. */
function rendererName() {
  try {
    const gl = document.createElement('canvas').getContext('webgl2') || document.createElement('canvas').getContext('webgl');
    if (!gl) return '';
    const info = gl.getExtension('WEBGL_debug_renderer_info');
    const name = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER) || '');
    const lose = gl.getExtension('WEBGL_lose_context');
    if (lose) lose.loseContext();
    return name;
  } catch (e) {
    return '';
  }
}

export class SceneView {
  constructor(container) {
    this.container = container;
    this.vehicles = new Map(); // name → { mesh, label, trail, slot, toSlot }
    this.follow = true;
    this.topDown = false;
    this.showTrails = true;
    this.showDesired = true;
    this.frames = 0; // renders so far (a test hook: the view is alive)
    this.ok = false;
    this._followAt = null; // the formation centre the camera last followed (three coords)
    this._pending = false;
    // Without a GPU (SwiftShader, llvmpipe) every frame is rasterised on the CPU the control loop
    // may share: no multisampling, one pixel per CSS pixel, and at most SOFTWARE_FPS frames a
    // second. With a GPU, a frame per snapshot.
    this.software = SOFTWARE_RENDERER.test(rendererName());
    this._minFrameMs = this.software ? 1000 / SOFTWARE_FPS : 0;
    this._lastFrameMs = -Infinity;
    try {
      this.renderer = new THREE.WebGLRenderer({ antialias: !this.software });
    } catch (e) {
      container.classList.add('no-webgl');
      container.textContent = `3-D view unavailable (${String(e.message || 'no WebGL here').replace(/[.\s]+$/, '')}); everything else works.`;
      return;
    }
    this.ok = true;
    this.renderer.setPixelRatio(this.software ? 1 : Math.min(window.devicePixelRatio || 1, 2));
    container.appendChild(this.renderer.domElement);

    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0x0f141b);
    this.scene.add(new THREE.HemisphereLight(0xdfe8ff, 0x303840, 2.0));
    const sun = new THREE.DirectionalLight(0xffffff, 1.6);
    sun.position.set(10, 30, 15);
    this.scene.add(sun);

    // The ground (NED z = 0) with a 5 m grid that moves with the formation in steps of its
    // cells, so that it is always under the vehicles and never appears to slide.
    this.grid = new THREE.GridHelper(200, 40, 0x3a4658, 0x222b38);
    this.scene.add(this.grid);
    this.compass = new THREE.Group();
    this.compass.add(new THREE.ArrowHelper(new THREE.Vector3(0, 0, -1), new THREE.Vector3(), 4, 0xff5d5d, 0.8, 0.4));
    this.compass.add(new THREE.ArrowHelper(new THREE.Vector3(1, 0, 0), new THREE.Vector3(), 4, 0x7bd88f, 0.8, 0.4));
    const n = textSprite('N', '#ff8a8a'); n.position.set(0, 0.4, -5); this.compass.add(n);
    const e = textSprite('E', '#9be3a8'); e.position.set(5, 0.4, 0); this.compass.add(e);
    this.scene.add(this.compass);

    // Graph edges between the vehicles, and the desired formation's edges between the slots.
    this.edgeLines = new Segments(new THREE.LineBasicMaterial({ color: 0x8fa3bf, transparent: true, opacity: 0.35 }));
    this.slotEdges = new Segments(new THREE.LineDashedMaterial({ color: 0xe0e6f0, dashSize: 0.25, gapSize: 0.18, transparent: true, opacity: 0.6 }));
    this.scene.add(this.edgeLines.object, this.slotEdges.object);

    const w = container.clientWidth || 800, h = container.clientHeight || 400;
    this.persp = new THREE.PerspectiveCamera(50, w / h, 0.1, 5000);
    this.ortho = new THREE.OrthographicCamera(-1, 1, 1, -1, 0.1, 10000);
    this.orthoHalfH = 7; // m of the map shown above and below the centre
    this.perspControls = new OrbitControls(this.persp, this.renderer.domElement);
    this.orthoControls = new OrbitControls(this.ortho, this.renderer.domElement);
    this.orthoControls.enableRotate = false; // a map: pan and zoom only, north stays up
    this.orthoControls.enabled = false;
    for (const c of [this.perspControls, this.orthoControls]) {
      c.addEventListener('change', () => this.requestRender());
    }
    this.resetView(new THREE.Vector3(0, 10, 0));

    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
  }

  get camera() { return this.topDown ? this.ortho : this.persp; }
  get controls() { return this.topDown ? this.orthoControls : this.perspControls; }

  resize() {
    if (!this.ok) return;
    const w = Math.max(1, this.container.clientWidth), h = Math.max(1, this.container.clientHeight);
    this.renderer.setSize(w, h, false);
    this.persp.aspect = w / h;
    this.persp.updateProjectionMatrix();
    const a = w / h;
    Object.assign(this.ortho, { left: -this.orthoHalfH * a, right: this.orthoHalfH * a, top: this.orthoHalfH, bottom: -this.orthoHalfH });
    this.ortho.updateProjectionMatrix();
    this.requestRender();
  }

  /** Puts both cameras back to their default pose around `centre` (three coords). */
  resetView(centre = this._followAt || new THREE.Vector3()) {
    if (!this.ok) return;
    // 3-D: from the south-east and above, looking at the formation.
    this.persp.position.copy(centre).add(new THREE.Vector3(6.5, 6, 9));
    this.perspControls.target.copy(centre);
    this.perspControls.update();
    // Top-down: straight above; the tiny southward offset fixes the azimuth so north is up.
    this.ortho.position.copy(centre).add(new THREE.Vector3(0, 500, 1e-3));
    this.ortho.zoom = 1;
    this.ortho.updateProjectionMatrix();
    this.orthoControls.target.copy(centre);
    this.orthoControls.update();
    this.requestRender();
  }

  /** Labels above the vehicle in 3-D; seen from above that would cover it, so south of it. */
  _labelOffset() {
    return this.topDown ? new THREE.Vector3(0, 0.5, 0.85) : new THREE.Vector3(0, 0.85, 0);
  }

  setTopDown(on) {
    this.topDown = !!on;
    this.perspControls.enabled = !this.topDown;
    this.orthoControls.enabled = this.topDown;
    for (const v of this.vehicles.values()) v.label.position.copy(v.pos).add(this._labelOffset());
    this.requestRender();
  }

  setTrails(on) {
    this.showTrails = !!on;
    for (const v of this.vehicles.values()) v.trail.line.visible = this.showTrails;
    this.requestRender();
  }

  setDesired(on) {
    this.showDesired = !!on;
    for (const v of this.vehicles.values()) { v.slot.visible = this.showDesired; v.toSlot.visible = this.showDesired; }
    this.slotEdges.object.visible = this.showDesired;
    this.requestRender();
  }

  _vehicle(name) {
    let v = this.vehicles.get(name);
    if (v) return v;
    const colour = colourOf(name);
    const mesh = quadMesh(colour);
    const label = textSprite(name, colour);
    const trail = new Trail(colour);
    trail.line.visible = this.showTrails;
    // The desired slot: a ring in the horizontal plane, the vehicle's colour.
    const slot = new THREE.Mesh(
      new THREE.TorusGeometry(0.45, 0.03, 8, 32),
      new THREE.MeshBasicMaterial({ color: colour, transparent: true, opacity: 0.8 }),
    );
    slot.rotation.x = Math.PI / 2;
    slot.visible = this.showDesired;
    const toSlot = new THREE.Line(new THREE.BufferGeometry().setFromPoints([new THREE.Vector3(), new THREE.Vector3()]),
      new THREE.LineBasicMaterial({ color: colour, transparent: true, opacity: 0.4 }));
    toSlot.frustumCulled = false;
    toSlot.visible = this.showDesired;
    this.scene.add(mesh, label, trail.line, slot, toSlot);
    v = { mesh, label, trail, slot, toSlot, pos: new THREE.Vector3(), slotPos: null };
    this.vehicles.set(name, v);
    return v;
  }

  /** Draws a snapshot (docs/api.md §3). */
  update(snap) {
    if (!this.ok || !snap || !Array.isArray(snap.vehicles)) return;
    const byName = new Map();
    for (const s of snap.vehicles) {
      const v = this._vehicle(s.name);
      byName.set(s.name, v);
      const has = finite3(s.p_m);
      v.mesh.visible = has;
      v.label.visible = has;
      if (!has) { v.slotPos = null; continue; }
      nedToThree(s.p_m, v.pos);
      v.mesh.position.copy(v.pos);
      if (Array.isArray(s.q_wxyz) && s.q_wxyz.length === 4 && s.q_wxyz.every(Number.isFinite)) {
        quatNedToThree(s.q_wxyz, v.mesh.quaternion);
      }
      v.label.position.copy(v.pos).add(this._labelOffset());
      v.trail.push(v.pos);
      // Vehicles out of the law (holding, lost, ...) are drawn faded.
      if (v.faded !== !s.in_law) {
        v.faded = !s.in_law;
        v.mesh.traverse((o) => {
          if (!o.material) return;
          if (o.userData.opacity === undefined) o.userData.opacity = o.material.transparent ? o.material.opacity : 1;
          o.material.transparent = true;
          o.material.opacity = v.faded ? 0.3 : o.userData.opacity;
        });
      }
    }

    // The desired formation where the formation is: centroid + (δ_j − mean δ) over the
    // vehicles in the law (the centroid is theirs too), using δ_j(t), so a transition is drawn
    // as it moves.
    const inLaw = snap.vehicles.filter((s) => s.in_law && finite3(s.offset_m) && finite3(s.p_m));
    const centroid = finite3(snap.centroid_m) ? nedToThree(snap.centroid_m) : null;
    if (centroid && inLaw.length) {
      const mean = [0, 1, 2].map((a) => inLaw.reduce((acc, s) => acc + s.offset_m[a], 0) / inLaw.length);
      for (const s of snap.vehicles) {
        const v = byName.get(s.name);
        const ok = s.in_law && finite3(s.offset_m) && finite3(s.p_m);
        v.slotPos = ok ? nedToThree([0, 1, 2].map((a) => snap.centroid_m[a] + s.offset_m[a] - mean[a])) : null;
      }
    } else {
      for (const v of byName.values()) v.slotPos = null;
    }
    for (const v of byName.values()) {
      const show = this.showDesired && v.slotPos !== null;
      v.slot.visible = show;
      v.toSlot.visible = show;
      if (v.slotPos) {
        v.slot.position.copy(v.slotPos);
        v.toSlot.geometry.setFromPoints([v.pos, v.slotPos]);
      }
    }

    // The graph: between vehicles (solid, faint) and between slots (dashed).
    const edges = Array.isArray(snap.edges) ? snap.edges : [];
    const seg = [], slotSeg = [];
    for (const e of edges) {
      const a = byName.get(e.a), b = byName.get(e.b);
      if (!a || !b || !a.mesh.visible || !b.mesh.visible) continue;
      seg.push(a.pos.x, a.pos.y, a.pos.z, b.pos.x, b.pos.y, b.pos.z);
      if (a.slotPos && b.slotPos) slotSeg.push(a.slotPos.x, a.slotPos.y, a.slotPos.z, b.slotPos.x, b.slotPos.y, b.slotPos.z);
    }
    this.edgeLines.set(seg);
    this.slotEdges.set(slotSeg);

    // Follow the formation (the law's centroid; the vehicles' mean when none is in the law):
    // move camera and target by how far the centre moved, which keeps whatever orbit and zoom
    // the user chose. Eased, so that the jump of the centroid when a vehicle leaves or joins
    // the law is a short glide rather than a jolt; a far jump (a restart) is followed at once.
    const centre = centroid || this._meanPos(byName);
    if (centre) {
      if (this._followAt === null) {
        this._followAt = centre.clone();
        this.resetView(centre);
      } else if (this.follow) {
        const d = centre.clone().sub(this._followAt);
        if (d.length() < 50) d.multiplyScalar(0.25);
        for (const [cam, ctl] of [[this.persp, this.perspControls], [this.ortho, this.orthoControls]]) {
          cam.position.add(d);
          ctl.target.add(d);
          ctl.update();
        }
        // (With follow off it stays put: turning follow on again glides back to the formation.)
        this._followAt.add(d);
      }
      // The grid and compass stay on the ground under the formation, snapped to the 5 m cells.
      const sx = Math.round(centre.x / 5) * 5, sz = Math.round(centre.z / 5) * 5;
      this.grid.position.set(sx, 0, sz);
      this.compass.position.set(sx, 0.02, sz);
    }
    this.requestRender();
  }

  _meanPos(byName) {
    const vis = [...byName.values()].filter((v) => v.mesh.visible);
    if (!vis.length) return null;
    return vis.reduce((acc, v) => acc.add(v.pos), new THREE.Vector3()).divideScalar(vis.length);
  }

  clearTrails() {
    for (const v of this.vehicles.values()) v.trail.clear();
    this.requestRender();
  }

  requestRender() {
    if (!this.ok || this._pending) return;
    this._pending = true;
    const wait = this._lastFrameMs + this._minFrameMs - performance.now();
    const frame = () => requestAnimationFrame((now) => {
      this._pending = false;
      this._lastFrameMs = now;
      this.renderer.render(this.scene, this.camera);
      this.frames++;
    });
    if (wait > 0) setTimeout(frame, wait); else frame();
  }
}
