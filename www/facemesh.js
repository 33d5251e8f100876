// MediaPipe face mesh (npm @mediapipe/face_mesh, vendored into vendor/face_mesh/ by
// scripts/build-www.sh): 478 landmarks (refineLandmarks adds the 10 iris points) in photo pixels.
// Runs offline: locateFile points every model and wasm file at the vendored copy.

const BASE = new URL("./vendor/face_mesh/", import.meta.url);
let loading = null;

function loadScript() {
  if (globalThis.FaceMesh) return Promise.resolve();
  return new Promise((resolve, reject) => {
    const s = document.createElement("script");
    s.src = new URL("face_mesh.js", BASE).href;
    s.onload = () => resolve();
    s.onerror = () => reject(new Error(`could not load ${s.src} (run scripts/build-www.sh to vendor MediaPipe)`));
    document.head.appendChild(s);
  });
}

function withTimeout(promise, ms, what) {
  let t;
  const timeout = new Promise((_, reject) => {
    t = setTimeout(() => reject(new Error(`${what} took over ${ms / 1000} s`)), ms);
  });
  return Promise.race([promise, timeout]).finally(() => clearTimeout(t));
}

class Detector {
  constructor() {
    this.mesh = new globalThis.FaceMesh({ locateFile: (file) => new URL(file, BASE).href });
    this.mesh.setOptions({
      maxNumFaces: 1,
      refineLandmarks: true, // 478 points, as SMIRK's demo uses
      minDetectionConfidence: 0.5,
      minTrackingConfidence: 0.5,
      selfieMode: false,
    });
    this.resolve = null;
    this.mesh.onResults((results) => {
      const r = this.resolve;
      this.resolve = null;
      if (r) r(results);
    });
  }

  /** @returns {Promise<Float32Array|null>} 478 x 2 in pixels, or null when no face is found */
  async detect(canvas) {
    // Each photo is a separate still: forget the previous face so the detector runs afresh.
    this.mesh.reset();
    const results = await new Promise((resolve, reject) => {
      this.resolve = resolve;
      this.mesh.send({ image: canvas }).catch(reject);
    });
    const faces = results.multiFaceLandmarks || [];
    if (!faces.length || faces[0].length < 478) return null;
    const pts = faces[0];
    const out = new Float32Array(478 * 2);
    for (let i = 0; i < 478; i++) {
      out[2 * i] = pts[i].x * canvas.width;
      out[2 * i + 1] = pts[i].y * canvas.height;
    }
    return out;
  }
}

/**
 * Finds the face in a canvas. Resolves to 478x2 landmarks in the canvas's pixels, or null when
 * MediaPipe sees no face; rejects when MediaPipe itself cannot run here (no WebGL, files missing).
 */
export async function detectFace(canvas, { timeoutMs = 60000 } = {}) {
  if (!loading) {
    loading = (async () => {
      await loadScript();
      const d = new Detector();
      await withTimeout(d.mesh.initialize(), timeoutMs, "loading MediaPipe face mesh");
      return d;
    })();
    loading.catch(() => { loading = null; });
  }
  const detector = await loading;
  return withTimeout(detector.detect(canvas), timeoutMs, "MediaPipe face detection");
}
