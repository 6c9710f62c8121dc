// The 2D fallback (no WebGL): a top view on a <canvas> 2D context, looking down the up axis.
// Plane coordinates of a world point p: u = (p - origin) . right, v = (p - origin) . forward; on screen
// x = width/2 + (u - cx) * scale, y = height/2 - (v - cy) * scale (device pixels). Drag pans, the wheel
// zooms about the cursor.
import { FRUSTUM_SEGMENTS, dot, frustumSegments, upFrame } from "./geometry.js";

const CSS = {
  background: "#10141a",
  trajectory: "#3fa7ff",
  keyframe: "#ffd54a",
  grid: "#2a3340",
  tracking: { ok: "#4caf50", weak: "#ff9800", lost: "#f44336", initializing: "#9e9e9e" },
};
export const POINT_SIZE = 3; // landmark squares, device pixels

export function createRenderer2d(container, model, onRender) {
  const canvas = document.createElement("canvas");
  container.appendChild(canvas);
  const ctx = canvas.getContext("2d", { alpha: false });
  if (!ctx) throw new Error("no 2D canvas context either");
  const view = { cx: 0, cy: 0, scale: 50 };
  const visible = { trajectory: true, keyframes: true, landmarks: true };
  let drawn = { trajectory: 0, keyframes: 0, landmarks: 0 };
  let scheduled = false;

  function requestRender() {
    if (scheduled) return;
    scheduled = true;
    requestAnimationFrame(() => {
      scheduled = false;
      draw();
      onRender();
    });
  }

  function plane(p) {
    const f = upFrame(model.up);
    const o = model.origin;
    const d = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
    return [dot(d, f.right), dot(d, f.forward)];
  }

  function screen(uv) {
    return [
      canvas.width / 2 + (uv[0] - view.cx) * view.scale,
      canvas.height / 2 - (uv[1] - view.cy) * view.scale,
    ];
  }

  function drawGrid() {
    const step = Math.pow(10, Math.ceil(Math.log10(80 / view.scale))); // >= 80 px between lines
    const u0 = view.cx - canvas.width / 2 / view.scale;
    const u1 = view.cx + canvas.width / 2 / view.scale;
    const v0 = view.cy - canvas.height / 2 / view.scale;
    const v1 = view.cy + canvas.height / 2 / view.scale;
    ctx.strokeStyle = CSS.grid;
    ctx.lineWidth = 1;
    ctx.beginPath();
    for (let u = Math.ceil(u0 / step) * step; u <= u1; u += step) {
      const [x] = screen([u, 0]);
      ctx.moveTo(Math.round(x) + 0.5, 0);
      ctx.lineTo(Math.round(x) + 0.5, canvas.height);
    }
    for (let v = Math.ceil(v0 / step) * step; v <= v1; v += step) {
      const [, y] = screen([0, v]);
      ctx.moveTo(0, Math.round(y) + 0.5);
      ctx.lineTo(canvas.width, Math.round(y) + 0.5);
    }
    ctx.stroke();
  }

  function drawSegments(segs, color, width) {
    ctx.strokeStyle = color;
    ctx.lineWidth = width;
    ctx.beginPath();
    for (let i = 0; i + 1 < segs.length; i += 2) {
      const a = screen(plane(segs[i]));
      const b = screen(plane(segs[i + 1]));
      ctx.moveTo(a[0], a[1]);
      ctx.lineTo(b[0], b[1]);
    }
    ctx.stroke();
  }

  function draw() {
    const dpr = window.devicePixelRatio || 1;
    ctx.fillStyle = CSS.background;
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    drawGrid();
    drawn = { trajectory: 0, keyframes: 0, landmarks: 0 };
    if (visible.landmarks) {
      const { xyz, rgb } = model.landmarks;
      const n = xyz.length / 3;
      const h = Math.floor(POINT_SIZE / 2);
      for (let i = 0; i < n; i++) {
        const [x, y] = screen(plane([xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2]]));
        ctx.fillStyle = `rgb(${rgb[3 * i]},${rgb[3 * i + 1]},${rgb[3 * i + 2]})`;
        ctx.fillRect(Math.floor(x) - h, Math.floor(y) - h, POINT_SIZE, POINT_SIZE);
      }
      drawn.landmarks = n;
    }
    if (visible.trajectory && model.poses.length) {
      ctx.strokeStyle = CSS.trajectory;
      ctx.lineWidth = 1.5 * dpr;
      ctx.beginPath();
      model.poses.forEach((pose, i) => {
        const [x, y] = screen(plane(pose.p));
        if (i === 0) ctx.moveTo(x, y);
        else ctx.lineTo(x, y);
      });
      if (model.poses.length === 1) ctx.lineTo(...screen(plane(model.poses[0].p)));
      ctx.stroke();
      drawn.trajectory = model.poses.length;
    }
    if (visible.keyframes) {
      const segs = [];
      for (const kf of model.keyframes.values()) segs.push(...frustumSegments(kf.T, model.frustumSize));
      drawSegments(segs, CSS.keyframe, dpr);
      drawn.keyframes = segs.length / (2 * FRUSTUM_SEGMENTS);
    }
    if (model.current) {
      const color = CSS.tracking[model.current.tracking] ?? CSS.tracking.lost;
      drawSegments(frustumSegments(model.current.T, model.frustumSize * 1.6), color, 2 * dpr);
    }
  }

  function resize() {
    const dpr = window.devicePixelRatio || 1;
    canvas.width = Math.max(1, Math.round(container.clientWidth * dpr));
    canvas.height = Math.max(1, Math.round(container.clientHeight * dpr));
    requestRender();
  }

  // Pan with a drag, zoom about the cursor with the wheel.
  let drag = null;
  canvas.addEventListener("pointerdown", (e) => {
    drag = { x: e.clientX, y: e.clientY, cx: view.cx, cy: view.cy };
    canvas.setPointerCapture(e.pointerId);
  });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    const dpr = window.devicePixelRatio || 1;
    view.cx = drag.cx - ((e.clientX - drag.x) * dpr) / view.scale;
    view.cy = drag.cy + ((e.clientY - drag.y) * dpr) / view.scale;
    requestRender();
  });
  canvas.addEventListener("pointerup", () => (drag = null));
  canvas.addEventListener(
    "wheel",
    (e) => {
      e.preventDefault();
      const dpr = window.devicePixelRatio || 1;
      const rect = canvas.getBoundingClientRect();
      const x = (e.clientX - rect.left) * dpr;
      const y = (e.clientY - rect.top) * dpr;
      const u = view.cx + (x - canvas.width / 2) / view.scale;
      const v = view.cy - (y - canvas.height / 2) / view.scale;
      view.scale *= Math.exp(-e.deltaY * 0.001);
      view.cx = u - (x - canvas.width / 2) / view.scale;
      view.cy = v + (y - canvas.height / 2) / view.scale;
      requestRender();
    },
    { passive: false },
  );

  new ResizeObserver(resize).observe(container);
  resize();

  return {
    kind: "2d",
    canvas,
    info: () => ({ version: "canvas 2d", renderer: "CanvasRenderingContext2D" }),
    update() {
      requestRender();
    },
    setVisible(layer, on) {
      visible[layer] = on;
      requestRender();
    },
    /** Centre the top view on the world box b = {min, max} and zoom so that it fills 90% of the canvas. */
    fit(b) {
      const us = [], vs = [];
      for (const x of [b.min[0], b.max[0]])
        for (const y of [b.min[1], b.max[1]])
          for (const z of [b.min[2], b.max[2]]) {
            const [u, v] = plane([x, y, z]);
            us.push(u);
            vs.push(v);
          }
      const du = Math.max(...us) - Math.min(...us);
      const dv = Math.max(...vs) - Math.min(...vs);
      view.cx = (Math.max(...us) + Math.min(...us)) / 2;
      view.cy = (Math.max(...vs) + Math.min(...vs)) / 2;
      view.scale = 0.9 * Math.min(canvas.width / Math.max(du, 1e-3), canvas.height / Math.max(dv, 1e-3));
      requestRender();
    },
    counts: () => ({ ...drawn }),
    debug: () => ({
      ...view,
      width: canvas.width,
      height: canvas.height,
      origin: [...model.origin],
      up: upFrame(model.up),
      pointSize: POINT_SIZE,
    }),
  };
}
