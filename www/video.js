// The demo's video input: a local video file (nothing leaves the page) decoded by a <video>
// element, one frame at a time through requestVideoFrameCallback (the video played, and paused
// on each new frame while it is read), drawn to a canvas, read by MediaPipe FaceLandmarker in
// VIDEO mode (detectForVideo; without a face the tracker crops where the last face was) and
// tracked by `smirk.track`. The tracked render and landmarks are drawn over the video in step
// with playback (pictures.js, as the photo's overlay). Per-frame parameters download as JSON or
// CSV.

import { createLandmarker } from "./landmarker.js";
import { dots, drawRenderOnPhoto } from "./pictures.js";

const MAX_WIDTH = 640; // frames are read at most this wide: the crop and the landmarker stay quick
const MAX_SECONDS = 30; // a video's tracked frames are kept in memory (a render each)
const FRAME_TIMEOUT_MS = 10000;
const CSV_FIELDS = ["expression", "jaw", "eyelid", "pose", "cam"];
const TRACK_RATE = 0.25; // playback rate while frames are read: slow enough that none slips past

/** Plays the video to its next frame and pauses there: that frame's metadata, or null at the
 * end. */
function nextFrame(video) {
  return new Promise((resolve, reject) => {
    let id = 0;
    const done = (meta) => {
      clearTimeout(timer);
      video.removeEventListener("ended", onEnded);
      resolve(meta);
    };
    const onEnded = () => {
      video.cancelVideoFrameCallback(id);
      done(null);
    };
    const timer = setTimeout(() => {
      video.cancelVideoFrameCallback(id);
      video.removeEventListener("ended", onEnded);
      reject(new Error(`the video gave no frame for ${FRAME_TIMEOUT_MS / 1000} s at ${video.currentTime.toFixed(2)} s`));
    }, FRAME_TIMEOUT_MS);
    video.addEventListener("ended", onEnded);
    id = video.requestVideoFrameCallback((_, meta) => {
      video.pause();
      done(meta);
    });
    video.play().catch((e) => {
      clearTimeout(timer);
      video.removeEventListener("ended", onEnded);
      video.cancelVideoFrameCallback(id);
      reject(new Error(`the video would not play (${e.message})`));
    });
  });
}

/** MediaPipe's 478 points of a detectForVideo result as photo pixels (478 x 2), or undefined. */
function landmarksOf(result, w, h) {
  const pts = result?.faceLandmarks?.[0];
  if (!pts || pts.length < 478) return undefined;
  const out = new Float32Array(478 * 2);
  for (let i = 0; i < 478; i++) {
    out[2 * i] = pts[i].x * w;
    out[2 * i + 1] = pts[i].y * h;
  }
  return out;
}

/** The CSV of tracked frames: frame, time, found, then one column per scalar parameter. */
export function framesToCsv(frames) {
  if (!frames.length) return "frame,time,found\n";
  const head = ["frame", "time", "found"];
  for (const k of CSV_FIELDS) for (let i = 0; i < frames[0].params[k].length; i++) head.push(`${k}.${i}`);
  const rows = frames.map((f) => [f.frame, f.time.toFixed(6), f.found ? 1 : 0, ...CSV_FIELDS.flatMap((k) => Array.from(f.params[k], (v) => v.toPrecision(7)))]);
  return [head, ...rows].map((r) => r.join(",")).join("\n") + "\n";
}

/** A tracked frame as plain JSON: its parameters (smoothed and raw) and what was found. */
function frameJson(f) {
  const arrays = (p) => Object.fromEntries(Object.entries(p).map(([k, v]) => [k, Array.from(v)]));
  return {
    frame: f.frame,
    time: f.time,
    found: f.found,
    ...(f.confidence != null ? { confidence: f.confidence } : {}),
    warnings: f.warnings,
    params: arrays(f.params),
    rawParams: arrays(f.rawParams),
    ...(f.blendshapes ? { blendshapes: f.blendshapes } : {}),
  };
}

/** Wires the video panel. `app` is the page's state (its `smirk`, `warming`). */
export function setUpVideo({ app, $, showError, download }) {
  const video = $("video");
  const overlay = $("video-overlay");
  const frameCanvas = document.createElement("canvas");
  const v = {
    name: "video",
    frames: [], // the tracked frames, in order: what is drawn and downloaded
    abort: null,
    tracking: false,
    landmarker: null, // FaceLandmarker in VIDEO mode, made on first use
    lastTs: 0, // detectForVideo wants increasing timestamps across runs
    playback: 0,
  };
  app.video = v; // for the console and the end-to-end test
  const status = (text) => { $("video-status").textContent = text; };
  const setBusy = (busy) => {
    v.tracking = busy;
    $("video-track").disabled = busy || !video.src;
    $("video-stop").disabled = !busy;
    $("video-play").disabled = busy || !v.frames.length;
    $("video-dl-json").disabled = busy || !v.frames.length;
    $("video-dl-csv").disabled = busy || !v.frames.length;
    $("video-dl-glb").disabled = busy || !v.frames.some((f) => f.found);
    document.body.dataset.video = busy ? "tracking" : v.frames.length ? "tracked" : "idle";
  };

  function knobs() {
    if (!$("video-smooth").checked) return false;
    return { minCutoff: Number($("video-min-cutoff").value), beta: Number($("video-beta").value) };
  }
  for (const id of ["video-min-cutoff", "video-beta"]) {
    const input = $(id);
    const out = $(`${id}-out`);
    const show = () => { out.textContent = Number(input.value).toFixed(2); };
    input.addEventListener("input", show);
    show();
  }
  $("video-smooth").onchange = () => {
    for (const id of ["video-min-cutoff", "video-beta"]) $(id).disabled = !$("video-smooth").checked;
  };

  /** The tracked frame shown at `time` (the last one at or before it). */
  function frameAt(time) {
    const f = v.frames;
    let lo = 0, hi = f.length - 1;
    if (hi < 0 || time < f[0].time - 1e-3) return null;
    while (lo < hi) {
      const mid = (lo + hi + 1) >> 1;
      if (f[mid].time <= time + 1e-3) lo = mid;
      else hi = mid - 1;
    }
    return f[lo];
  }

  /** The overlay of one tracked frame: its render through its crop, its landmarks, a flag. */
  function drawOverlay(f) {
    const ctx = overlay.getContext("2d");
    ctx.clearRect(0, 0, overlay.width, overlay.height);
    if (!f) return;
    if ($("video-show-render").checked && f.render) drawRenderOnPhoto(ctx, f.render, f.cropTransform);
    dots(ctx, f.landmarks, Math.max(1.5, overlay.width / 300), f.found ? "#ff3d7f" : "#8b93a3");
    const flags = [];
    if (!f.found) flags.push("face lost");
    if (f.lowConfidence) flags.push(`low confidence ${f.confidence.toFixed(2)}`);
    if (flags.length) {
      ctx.font = `${Math.round(overlay.width / 30)}px system-ui, sans-serif`;
      ctx.fillStyle = "#d64545";
      ctx.fillText(flags.join(", "), 8, Math.round(overlay.width / 24));
    }
    overlay.dataset.frame = String(f.frame);
  }

  async function detector() {
    if (v.landmarker) return v.landmarker;
    try {
      v.landmarker = await createLandmarker("VIDEO");
    } catch (e) {
      console.warn("smirk demo: FaceLandmarker (VIDEO) could not start; tracking without landmarks:", e);
      v.landmarker = false;
    }
    return v.landmarker;
  }

  /** The video's frames as { image, time, landmarks }, one per presented frame, until it ends,
   * `signal` aborts or MAX_SECONDS. */
  async function* frames(signal, landmarker) {
    const w = frameCanvas.width, h = frameCanvas.height;
    const ctx = frameCanvas.getContext("2d", { willReadFrequently: true });
    let last = -Infinity;
    v.detected = 0;
    v.capped = false;
    while (!signal.aborted) {
      // Only when this frame is wanted: while the page reads a frame (the main thread busy), a
      // playing video's frame callbacks wait, and the frames between are skipped.
      const meta = await nextFrame(video);
      if (!meta) break;
      const time = meta.mediaTime;
      if (time <= last) continue; // a frame presented twice (after a pause)
      if (time > MAX_SECONDS) {
        v.capped = true;
        break;
      }
      last = time;
      ctx.drawImage(video, 0, 0, w, h);
      const image = ctx.getImageData(0, 0, w, h);
      let landmarks;
      if (landmarker) {
        v.lastTs = Math.max(v.lastTs + 1, performance.now());
        landmarks = landmarksOf(landmarker.detectForVideo(frameCanvas, v.lastTs), w, h);
        if (landmarks) v.detected++;
      }
      yield { image, time, landmarks };
    }
  }

  async function track() {
    if (!app.smirk) return showError("the model is not loaded yet", "tracking the video");
    if (v.tracking) return;
    const smooth = knobs();
    let settings = null;
    v.abort = new AbortController();
    v.aborted = false;
    v.frames = [];
    drawOverlay(null);
    setBusy(true);
    const t0 = performance.now();
    try {
      await app.warming; // one call on the model at a time
      status("Starting MediaPipe FaceLandmarker (video mode)…");
      const landmarker = await detector();
      video.pause();
      video.currentTime = 0;
      // Played slowly and paused on each new frame, so that none slips past while one is read.
      video.playbackRate = TRACK_RATE;
      // One view a frame (the photo's views cost an encoder pass each), and no landmark fit: a
      // fitted read is off the encoder's own, which the cycle confidence would flag every time.
      settings = { views: app.smirk.views, fit: app.smirk.fit };
      app.smirk.views = 1;
      app.smirk.fit = 0;
      const options = { smooth, signal: v.abort.signal, onProgress: ({ frame, time }) => {
        $("video-progress").value = Math.min(1, time / Math.min(video.duration || 1, MAX_SECONDS));
        status(`Tracking… frame ${frame + 1} at ${time.toFixed(2)} s (${((frame + 1) / ((performance.now() - t0) / 1000)).toFixed(1)} frames/s).`);
      } };
      for await (const f of app.smirk.track(frames(v.abort.signal, landmarker), options)) {
        f.lowConfidence = f.confidence != null && f.warnings.some((w) => /low confidence/.test(w));
        delete f.vertices; // not drawn or downloaded; a video's frames add up
        v.frames.push(f);
        drawOverlay(f);
      }
      const s = (performance.now() - t0) / 1000;
      const low = v.frames.filter((f) => f.lowConfidence).map((f) => f.frame);
      const lost = v.frames.filter((f) => !f.found).length;
      $("video-flags").textContent = low.length
        ? `Low confidence (the re-render's re-read moved): frames ${low.join(", ")}.`
        : v.frames.some((f) => f.confidence != null) ? "No low-confidence frames." : "";
      status(`${v.aborted ? "Stopped" : "Tracked"}: ${v.frames.length} frames in ${s.toFixed(1)} s (${(v.frames.length / s).toFixed(1)} frames/s, landmarks on ${v.detected} by MediaPipe${landmarker ? "" : ", which could not start"}${lost ? `, face lost on ${lost}` : ""})${v.capped ? `; the demo keeps the first ${MAX_SECONDS} s` : ""}.`);
      $("video-progress").value = 1;
    } catch (e) {
      showError(e, "tracking the video");
      status(`Tracking stopped by an error after ${v.frames.length} frames.`);
    } finally {
      video.pause();
      video.playbackRate = 1;
      if (settings && app.smirk) Object.assign(app.smirk, settings);
      v.abort = null;
      setBusy(false);
    }
  }

  /** While the video plays (not tracking), the tracked overlay of each presented frame. */
  function followPlayback() {
    const gen = ++v.playback;
    const step = (_, meta) => {
      if (gen !== v.playback || v.tracking) return;
      drawOverlay(frameAt(meta.mediaTime));
      if (!video.paused && !video.ended) video.requestVideoFrameCallback(step);
    };
    video.requestVideoFrameCallback(step);
  }

  $("video-input").addEventListener("change", (e) => {
    const file = e.target.files[0];
    e.target.value = "";
    if (!file) return;
    if (file.type && !file.type.startsWith("video/")) return showError(`${file.name} is not a video (${file.type})`, "opening the video");
    v.abort?.abort();
    if (video.src) URL.revokeObjectURL(video.src);
    v.name = file.name.replace(/\.[^.]*$/, "") || "video";
    v.frames = [];
    drawOverlay(null);
    video.src = URL.createObjectURL(file);
    status(`Opening ${file.name}…`);
    setBusy(false);
    $("video-track").disabled = true;
  });
  video.addEventListener("loadedmetadata", () => {
    const scale = Math.min(1, MAX_WIDTH / video.videoWidth);
    frameCanvas.width = overlay.width = Math.max(1, Math.round(video.videoWidth * scale));
    frameCanvas.height = overlay.height = Math.max(1, Math.round(video.videoHeight * scale));
    status(`${video.videoWidth}x${video.videoHeight}, ${video.duration.toFixed(1)} s: press Track (frames read at ${frameCanvas.width}x${frameCanvas.height}).`);
    setBusy(false);
  });
  video.addEventListener("error", () => {
    showError(video.error?.message || "this browser cannot decode it", "opening the video");
    status("The video could not be opened.");
  });
  // Played or moved by hand after tracking: the overlay follows.
  video.addEventListener("seeked", () => { if (!v.tracking) drawOverlay(frameAt(video.currentTime)); });
  video.addEventListener("play", () => { if (!v.tracking && v.frames.length) followPlayback(); });
  $("video-track").onclick = track;
  $("video-stop").onclick = () => { v.aborted = true; v.abort?.abort(); };
  $("video-play").onclick = () => {
    video.currentTime = 0;
    video.play().catch((e) => showError(e, "playing the video"));
  };
  $("video-dl-json").onclick = () => {
    download(new Blob([JSON.stringify(v.frames.map(frameJson))], { type: "application/json" }), `${v.name}-smirk-track.json`);
  };
  $("video-dl-glb").onclick = () => {
    try {
      download(new Blob([app.smirk.exportGlbAnimation(v.frames)], { type: "model/gltf-binary" }), `${v.name}-smirk-track.glb`);
    } catch (e) {
      showError(e, "exporting the glTF animation");
    }
  };
  $("video-dl-csv").onclick = () => {
    download(new Blob([framesToCsv(v.frames)], { type: "text/csv" }), `${v.name}-smirk-track.csv`);
  };
  setBusy(false);
}
