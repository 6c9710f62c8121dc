// Geometry shared by the 3D and the 2D renderer (no three.js here, so the 2D fallback loads without it).
// Conventions (DESIGN.md): T_w_c maps camera to world, 4 rows of 4; quaternions are Hamilton (w, x, y, z);
// the camera frame is x right, y down, z forward.

/** R_w_c (3 rows of 3) of a unit Hamilton quaternion (w, x, y, z). */
export function quaternionToRotation(q) {
  const [w, x, y, z] = q;
  return [
    [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
    [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
    [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
  ];
}

/** T_w_c (4 rows of 4) of a position and a quaternion (a TrajectoryPose). */
export function poseMatrix(position, quaternion) {
  const R = quaternionToRotation(quaternion);
  return [
    [R[0][0], R[0][1], R[0][2], position[0]],
    [R[1][0], R[1][1], R[1][2], position[1]],
    [R[2][0], R[2][1], R[2][2], position[2]],
    [0, 0, 0, 1],
  ];
}

/** p_w = T_w_c p_c. */
export function transformPoint(T, p) {
  return [
    T[0][0] * p[0] + T[0][1] * p[1] + T[0][2] * p[2] + T[0][3],
    T[1][0] * p[0] + T[1][1] * p[1] + T[1][2] * p[2] + T[1][3],
    T[2][0] * p[0] + T[2][1] * p[1] + T[2][2] * p[2] + T[2][3],
  ];
}

// A camera pyramid in the camera frame: apex at the centre, image rectangle at z = 1 (4:3, y down), and
// a tick above the image's top edge (-y) so that the image's up direction reads in the drawing.
const APEX = [0, 0, 0];
const CORNERS = [
  [-0.6, -0.45, 1], // top left
  [0.6, -0.45, 1], // top right
  [0.6, 0.45, 1], // bottom right
  [-0.6, 0.45, 1], // bottom left
];
const TICK = [0, -0.7, 1];
export const FRUSTUM_SEGMENTS = 10;

/** World segments of a camera frustum of depth `size` at T_w_c: FRUSTUM_SEGMENTS pairs of points. */
export function frustumSegments(T, size) {
  const s = (p) => transformPoint(T, [p[0] * size, p[1] * size, p[2] * size]);
  const apex = s(APEX);
  const c = CORNERS.map(s);
  const out = [];
  for (let i = 0; i < 4; i++) out.push(apex, c[i]); // the four edges from the centre
  for (let i = 0; i < 4; i++) out.push(c[i], c[(i + 1) % 4]); // the image rectangle
  out.push(c[0], s(TICK), s(TICK), c[1]); // the "up" tick over the top edge
  return out;
}

/** Axis-aligned bounds of [x, y, z] points and of flat xyz arrays: {min, max} or null when empty. */
export function bounds(pointLists, flatLists = [], robustFlat = []) {
  const min = [Infinity, Infinity, Infinity];
  const max = [-Infinity, -Infinity, -Infinity];
  const add = (x, y, z) => {
    if (x < min[0]) min[0] = x;
    if (y < min[1]) min[1] = y;
    if (z < min[2]) min[2] = z;
    if (x > max[0]) max[0] = x;
    if (y > max[1]) max[1] = y;
    if (z > max[2]) max[2] = z;
  };
  for (const list of pointLists) for (const p of list) add(p[0], p[1], p[2]);
  for (const a of flatLists) for (let i = 0; i + 2 < a.length; i += 3) add(a[i], a[i + 1], a[i + 2]);
  // Landmarks: a few far outliers (bad triangulations) would shrink everything else to a dot, so the
  // 2nd-98th percentile box per axis is used once there are enough of them.
  for (const a of robustFlat) {
    const n = a.length / 3;
    if (n === 0) continue;
    if (n < 50) {
      for (let i = 0; i < a.length; i += 3) add(a[i], a[i + 1], a[i + 2]);
      continue;
    }
    const lo = [], hi = [];
    for (let k = 0; k < 3; k++) {
      const v = new Float64Array(n);
      for (let i = 0; i < n; i++) v[i] = a[3 * i + k];
      v.sort();
      lo.push(v[Math.floor(0.02 * (n - 1))]);
      hi.push(v[Math.ceil(0.98 * (n - 1))]);
    }
    add(lo[0], lo[1], lo[2]);
    add(hi[0], hi[1], hi[2]);
  }
  return min[0] === Infinity ? null : { min, max };
}

/** Up vector and the two horizontal axes (right, forward on screen in a top view) of an up-axis name. */
export function upFrame(name) {
  // Looking down from +up: screen right x screen forward = up (a right-handed top view).
  if (name === "+z") return { up: [0, 0, 1], right: [1, 0, 0], forward: [0, 1, 0] };
  return { up: [0, -1, 0], right: [1, 0, 0], forward: [0, 0, 1] };
}

export const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
