// The 3D renderer (three.js, WebGL 2): trajectory line, keyframe frusta, latest pose, landmark cloud, a
// ground grid, orbit controls. It draws on demand (a change, a control move, a resize), not every frame.
// Coordinates go to the GPU relative to model.origin: float32 would lose centimetres at ECEF magnitudes.
import * as THREE from "three";
import { OrbitControls } from "./vendor/three-0.187.0/OrbitControls.js";
import { frustumSegments, upFrame } from "./geometry.js";

export const COLORS = {
  background: 0x10141a,
  trajectory: 0x3fa7ff,
  keyframe: 0xffd54a,
  grid: 0x2a3340,
  gridCenter: 0x3a4656,
  tracking: { ok: 0x4caf50, weak: 0xff9800, lost: 0xf44336, initializing: 0x9e9e9e },
};

function growable(initial) {
  return { array: new Float32Array(initial * 3), count: 0 };
}

/** Make the renderer; throws when WebGL 2 cannot be had (the caller falls back to 2D). */
export function createRenderer3d(container, model, onRender) {
  const renderer = new THREE.WebGLRenderer({ antialias: true });
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  container.appendChild(renderer.domElement);

  const scene = new THREE.Scene();
  scene.background = new THREE.Color(COLORS.background);
  const camera = new THREE.PerspectiveCamera(50, 1, 0.01, 1000);
  camera.position.set(3, -3, -3);
  let controls = null;

  // Trajectory: one line strip, grown by doubling; only the new vertices are written on a live append.
  const traj = growable(1024);
  const trajGeom = new THREE.BufferGeometry();
  let trajAttr = new THREE.BufferAttribute(traj.array, 3).setUsage(THREE.DynamicDrawUsage);
  trajGeom.setAttribute("position", trajAttr);
  trajGeom.setDrawRange(0, 0);
  const trajLine = new THREE.Line(trajGeom, new THREE.LineBasicMaterial({ color: COLORS.trajectory }));
  trajLine.frustumCulled = false;
  let trajEpoch = -1;

  const kfGeom = new THREE.BufferGeometry();
  const kfLines = new THREE.LineSegments(kfGeom, new THREE.LineBasicMaterial({ color: COLORS.keyframe }));
  kfLines.frustumCulled = false;
  let kfDrawn = 0;

  const curGeom = new THREE.BufferGeometry();
  const curMat = new THREE.LineBasicMaterial({ color: COLORS.tracking.initializing });
  const curLines = new THREE.LineSegments(curGeom, curMat);
  curLines.frustumCulled = false;

  const lmGeom = new THREE.BufferGeometry();
  const lmPoints = new THREE.Points(
    lmGeom,
    new THREE.PointsMaterial({ size: 3, sizeAttenuation: false, vertexColors: true }),
  );
  lmPoints.frustumCulled = false;
  let lmDrawn = 0;

  let grid = null;
  scene.add(lmPoints, trajLine, kfLines, curLines);

  // sRGB bytes -> the linear working colour space of three.js (its output is sRGB again, so a landmark's
  // colour reaches the screen as sent).
  const srgbToLinear = new Float32Array(256);
  for (let i = 0; i < 256; i++) {
    const c = i / 255;
    srgbToLinear[i] = c <= 0.04045 ? c / 12.92 : Math.pow((c + 0.055) / 1.055, 2.4);
  }

  let scheduled = false;
  function requestRender() {
    if (scheduled) return;
    scheduled = true;
    requestAnimationFrame(() => {
      scheduled = false;
      renderer.render(scene, camera);
      onRender();
    });
  }

  function makeControls() {
    if (controls) controls.dispose();
    controls = new OrbitControls(camera, renderer.domElement);
    controls.addEventListener("change", requestRender);
  }

  function resize() {
    const w = Math.max(1, container.clientWidth);
    const h = Math.max(1, container.clientHeight);
    renderer.setSize(w, h, false);
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
    requestRender();
  }

  function writeTrajectory() {
    const o = model.origin;
    const poses = model.poses;
    let from = trajEpoch === model.trajectoryEpoch ? traj.count : 0;
    if (poses.length * 3 > traj.array.length) {
      let cap = traj.array.length / 3;
      while (cap < poses.length) cap *= 2;
      traj.array = new Float32Array(cap * 3);
      trajAttr = new THREE.BufferAttribute(traj.array, 3).setUsage(THREE.DynamicDrawUsage);
      trajGeom.setAttribute("position", trajAttr);
      from = 0;
    }
    for (let i = from; i < poses.length; i++) {
      const p = poses[i].p;
      traj.array[3 * i] = p[0] - o[0];
      traj.array[3 * i + 1] = p[1] - o[1];
      traj.array[3 * i + 2] = p[2] - o[2];
    }
    if (from < poses.length) {
      trajAttr.clearUpdateRanges();
      trajAttr.addUpdateRange(3 * from, 3 * (poses.length - from));
      trajAttr.needsUpdate = true;
    }
    traj.count = poses.length;
    trajEpoch = model.trajectoryEpoch;
    trajGeom.setDrawRange(0, traj.count);
  }

  function segmentsToAttribute(geom, segments) {
    const o = model.origin;
    const a = new Float32Array(segments.length * 3);
    for (let i = 0; i < segments.length; i++) {
      a[3 * i] = segments[i][0] - o[0];
      a[3 * i + 1] = segments[i][1] - o[1];
      a[3 * i + 2] = segments[i][2] - o[2];
    }
    geom.setAttribute("position", new THREE.BufferAttribute(a, 3));
    geom.setDrawRange(0, segments.length);
  }

  function writeKeyframes() {
    const segs = [];
    for (const kf of model.keyframes.values()) segs.push(...frustumSegments(kf.T, model.frustumSize));
    segmentsToAttribute(kfGeom, segs);
    kfDrawn = model.keyframes.size;
  }

  function writeCurrent() {
    const cur = model.current;
    segmentsToAttribute(curGeom, cur ? frustumSegments(cur.T, model.frustumSize * 1.6) : []);
    curMat.color.setHex(COLORS.tracking[cur ? cur.tracking : "initializing"] ?? COLORS.tracking.lost);
  }

  function writeLandmarks() {
    const { xyz, rgb } = model.landmarks;
    const n = xyz.length / 3;
    const o = model.origin;
    const pos = new Float32Array(xyz.length);
    const col = new Float32Array(xyz.length);
    for (let i = 0; i < n; i++) {
      for (let k = 0; k < 3; k++) {
        pos[3 * i + k] = xyz[3 * i + k] - o[k];
        col[3 * i + k] = srgbToLinear[rgb[3 * i + k]];
      }
    }
    lmGeom.setAttribute("position", new THREE.BufferAttribute(pos, 3));
    lmGeom.setAttribute("color", new THREE.BufferAttribute(col, 3));
    lmGeom.setDrawRange(0, n);
    lmDrawn = n;
  }

  function niceStep(x) {
    const e = Math.pow(10, Math.floor(Math.log10(x)));
    return [1, 2, 5, 10].map((m) => m * e).find((s) => s >= x);
  }

  function writeGrid(b) {
    if (grid) {
      scene.remove(grid);
      grid.geometry.dispose();
      grid.material.dispose();
      grid = null;
    }
    if (!b) return;
    const { up } = upFrame(model.up);
    const o = model.origin;
    const span = Math.max(b.max[0] - b.min[0], b.max[1] - b.min[1], b.max[2] - b.min[2], 0.5);
    const step = niceStep(span / 10);
    const divisions = Math.max(2, 2 * Math.ceil((0.6 * span) / step));
    grid = new THREE.GridHelper(divisions * step, divisions, COLORS.gridCenter, COLORS.grid);
    const c = [0, 1, 2].map((k) => (b.min[k] + b.max[k]) / 2 - o[k]);
    if (model.up === "+z") {
      grid.rotation.x = Math.PI / 2; // GridHelper lies in x-z; turn it into x-y
      grid.position.set(c[0], c[1], b.min[2] - o[2]);
    } else {
      grid.position.set(c[0], b.max[1] - o[1], c[2]); // up is -y: the floor is at the largest y
    }
    grid.position.x = Math.round(grid.position.x / step) * step;
    if (up[2] === 0) grid.position.z = Math.round(grid.position.z / step) * step;
    else grid.position.y = Math.round(grid.position.y / step) * step;
    scene.add(grid);
  }

  const layers = { trajectory: trajLine, keyframes: kfLines, landmarks: lmPoints };

  makeControls();
  new ResizeObserver(resize).observe(container);
  renderer.domElement.addEventListener("webglcontextlost", (e) => {
    e.preventDefault();
    model.onError?.("the WebGL context was lost; reload the page");
  });
  resize();

  return {
    kind: "webgl",
    canvas: renderer.domElement,
    info: () => {
      const gl = renderer.getContext();
      const dbg = gl.getExtension("WEBGL_debug_renderer_info");
      return {
        version: gl.getParameter(gl.VERSION),
        renderer: dbg ? gl.getParameter(dbg.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER),
      };
    },
    update(parts) {
      if (parts.has("trajectory")) writeTrajectory();
      if (parts.has("keyframes")) writeKeyframes();
      if (parts.has("current")) writeCurrent();
      if (parts.has("landmarks")) writeLandmarks();
      requestRender();
    },
    setVisible(layer, on) {
      layers[layer].visible = on;
      requestRender();
    },
    /** Look at the world box b = {min, max} from above and behind, with model.up as the orbit axis. */
    fit(b) {
      const f = upFrame(model.up);
      const o = model.origin;
      const c = new THREE.Vector3(...[0, 1, 2].map((k) => (b.min[k] + b.max[k]) / 2 - o[k]));
      const r = Math.max(0.5 * Math.hypot(...[0, 1, 2].map((k) => b.max[k] - b.min[k])), 0.25);
      const dir = new THREE.Vector3(...f.up)
        .multiplyScalar(0.75)
        .addScaledVector(new THREE.Vector3(...f.forward), -0.9)
        .addScaledVector(new THREE.Vector3(...f.right), 0.35)
        .normalize();
      const dist = (1.1 * r) / Math.sin(THREE.MathUtils.degToRad(camera.fov / 2));
      camera.up.set(...f.up);
      camera.position.copy(c).addScaledVector(dir, dist);
      camera.near = dist / 1000;
      camera.far = dist * 100;
      camera.lookAt(c);
      camera.updateProjectionMatrix();
      makeControls(); // OrbitControls takes its orbit axis from camera.up when it is made
      controls.target.copy(c);
      controls.update();
      writeGrid(b);
      requestRender();
    },
    counts: () => ({
      trajectory: trajLine.visible ? traj.count : 0,
      keyframes: kfLines.visible ? kfDrawn : 0,
      landmarks: lmPoints.visible ? lmDrawn : 0,
    }),
    /** What the GPU buffers hold, in world coordinates, and the camera (for tests and debugging). */
    debug() {
      const o = model.origin;
      const world = (a, n) => Array.from(a.subarray(0, 3 * n), (v, i) => v + o[i % 3]);
      camera.updateMatrixWorld();
      return {
        trajectory: world(traj.array, traj.count),
        keyframeSegments: kfGeom.attributes.position
          ? world(kfGeom.attributes.position.array, kfGeom.drawRange.count)
          : [],
        landmarks: lmGeom.attributes.position ? world(lmGeom.attributes.position.array, lmDrawn) : [],
        origin: [...o],
        // camera matrices of the world relative to the origin (column-major, as three.js stores them)
        view: camera.matrixWorldInverse.elements.slice(),
        projection: camera.projectionMatrix.elements.slice(),
        width: renderer.domElement.width,
        height: renderer.domElement.height,
        pointSize: lmPoints.material.size * renderer.getPixelRatio(),
      };
    },
  };
}
