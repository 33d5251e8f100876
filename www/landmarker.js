// MediaPipe FaceLandmarker (npm @mediapipe/tasks-vision, vendored into vendor/tasks-vision/ by
// scripts/build-www.sh, with its model face_landmarker.task in vendor/face_landmarker/): 478
// landmarks (468 mesh points + 10 iris points, as SMIRK's demo uses), 52 blendshape scores and
// the facial transformation matrix, for one still photo at a time. Runs offline: every wasm and
// model file comes from this site. The CPU delegate (XNNPACK): the GPU one runs too, but takes
// 11-13 s per photo on chromium's software WebGL against about 1 s, and a photo is read once.

const BASE = new URL("./vendor/", import.meta.url);
const MODEL = new URL("face_landmarker/face_landmarker.task", BASE);
const SETUP = "run scripts/build-www.sh to vendor MediaPipe";
let loading = null;

function withTimeout(promise, ms, what) {
  let t;
  const timeout = new Promise((_, reject) => {
    t = setTimeout(() => reject(new Error(`${what} took over ${ms / 1000} s`)), ms);
  });
  return Promise.race([promise, timeout]).finally(() => clearTimeout(t));
}

async function fetchModel() {
  let res;
  try {
    res = await fetch(MODEL);
  } catch (e) {
    throw new Error(`could not fetch ${MODEL.pathname} (${e.message})`);
  }
  if (!res.ok) throw new Error(`${MODEL.pathname}: HTTP ${res.status} (${SETUP})`);
  return new Uint8Array(await res.arrayBuffer());
}

/** A FaceLandmarker in `runningMode` "IMAGE" (the photo's, below) or "VIDEO" (`detectForVideo`,
 * www/video.js). */
export async function createLandmarker(runningMode = "IMAGE") {
  let vision;
  try {
    vision = await import(new URL("tasks-vision/vision_bundle.mjs", BASE).href);
  } catch (e) {
    throw new Error(`could not load MediaPipe tasks-vision from vendor/tasks-vision/ (${e.message}; ${SETUP})`);
  }
  const [fileset, model] = await Promise.all([
    vision.FilesetResolver.forVisionTasks(new URL("tasks-vision/wasm", BASE).href),
    fetchModel(),
  ]);
  return vision.FaceLandmarker.createFromOptions(fileset, {
    baseOptions: { modelAssetBuffer: model, delegate: "CPU" },
    runningMode,
    numFaces: 1,
    outputFaceBlendshapes: true,
    outputFacialTransformationMatrixes: true,
  });
}

/**
 * Head yaw, pitch and roll in degrees from a 4x4 facial transformation matrix (tasks-vision's
 * `data` is column-major), decomposed as R = Ry·Rx·Rz: the convention of `head_pose_deg` in the
 * project's data folders and of `smirk evaluate`.
 */
export function headPoseFromMatrix(data) {
  const r = (i, j) => data[j * 4 + i];
  return rotationToHeadPose(r);
}

/** The same decomposition of a 3x3 rotation given as r(row, column). */
export function rotationToHeadPose(r) {
  const deg = 180 / Math.PI;
  return {
    yaw: Math.atan2(r(0, 2), r(2, 2)) * deg,
    pitch: Math.asin(Math.max(-1, Math.min(1, -r(1, 2)))) * deg,
    roll: Math.atan2(r(1, 0), r(1, 1)) * deg,
  };
}

/** Yaw, pitch and roll (degrees, as above) of an axis-angle rotation: SMIRK's global pose. */
export function headPoseFromAxisAngle(pose) {
  const v = [0, 1, 2].map((i) => Number(pose?.[i] ?? 0));
  const angle = Math.hypot(...v.map((x) => x + 1e-8)); // as the Rust side's rodrigues
  const [x, y, z] = v.map((c) => c / angle);
  const k = [[0, -z, y], [z, 0, -x], [-y, x, 0]];
  const k2 = (i, j) => k[i][0] * k[0][j] + k[i][1] * k[1][j] + k[i][2] * k[2][j];
  const s = Math.sin(angle), c = Math.cos(angle);
  return rotationToHeadPose((i, j) => (i === j ? 1 : 0) + s * k[i][j] + (1 - c) * k2(i, j));
}

/**
 * Finds the face in a canvas. Resolves to null when MediaPipe sees no face, else to
 * { landmarks: 478 x 2 in the canvas's pixels, blendshapes: { name: score }, headPose:
 * { yaw, pitch, roll } in degrees (null without a matrix), startMs: the FaceLandmarker's start
 * (first photo only) }. Rejects when FaceLandmarker cannot run here (files missing, no wasm).
 */
export async function detectFace(canvas, { timeoutMs = 60000 } = {}) {
  const first = !loading;
  if (first) {
    loading = (async () => {
      const t0 = performance.now();
      const landmarker = await withTimeout(createLandmarker(), timeoutMs, "starting MediaPipe FaceLandmarker");
      return { landmarker, startMs: performance.now() - t0 };
    })();
    loading.catch(() => { loading = null; }); // a failed start is retried on the next photo
  }
  const { landmarker, startMs } = await loading;
  const result = landmarker.detect(canvas);
  const pts = result.faceLandmarks?.[0];
  if (!pts || pts.length < 478) return null;
  const landmarks = new Float32Array(478 * 2);
  for (let i = 0; i < 478; i++) {
    landmarks[2 * i] = pts[i].x * canvas.width;
    landmarks[2 * i + 1] = pts[i].y * canvas.height;
  }
  const blendshapes = {};
  for (const c of result.faceBlendshapes?.[0]?.categories || []) blendshapes[c.categoryName] = c.score;
  const matrix = result.facialTransformationMatrixes?.[0];
  const headPose = matrix?.data?.length === 16 ? headPoseFromMatrix(matrix.data) : null;
  return { landmarks, blendshapes, headPose, startMs: first ? startMs : null };
}
