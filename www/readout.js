// The demo's face readout: MediaPipe FaceLandmarker's blendshape scores and head pose for the
// photo, beside what SMIRK read (its jaw opening, eyelids, global pose, the bundle's ARKit scores
// and the cycle confidence), in one small table.

import { headPoseFromAxisAngle } from "./landmarker.js";

const $ = (id) => document.getElementById(id);
const fmt = (v, digits = 2) => (Number.isFinite(v) ? v.toFixed(digits) : "—");
const deg = (p) => (p ? `${[p.yaw, p.pitch, p.roll].map((a) => Math.round(a) || 0).join(" / ")}°` : "—");
// The rows' own blendshapes: left out of the "also" line.
const SHOWN = ["jawOpen", "eyeBlinkLeft", "eyeBlinkRight", "mouthSmileLeft", "mouthSmileRight", "_neutral"];

function row(label, title, mediapipe, smirk) {
  const tr = document.createElement("tr");
  const th = Object.assign(document.createElement("th"), { scope: "row", textContent: label, title });
  tr.append(th, ...[mediapipe, smirk].map((text) => Object.assign(document.createElement("td"), { textContent: text })));
  return tr;
}

/**
 * Shows `face` (detectFace's result: blendshapes, headPose; null when MediaPipe found no face or
 * could not run) beside `rec`'s parameters (null before the reconstruction); hides the table when
 * there is neither.
 */
export function showFaceReadout(face, rec) {
  const table = $("face-readout");
  const body = table.tBodies[0];
  table.hidden = !face && !rec;
  if (table.hidden) return;
  const b = face?.blendshapes || {};
  const p = rec?.params;
  const a = rec?.blendshapes || {};
  const pair = (l, r) => (Number.isFinite(l) || Number.isFinite(r) ? `${fmt(l)} / ${fmt(r)}` : "—");
  body.replaceChildren(
    row("head yaw/pitch/roll", "MediaPipe: from its facial transformation matrix (R = Ry·Rx·Rz); SMIRK: its global pose, decomposed the same way",
      deg(face?.headPose), p ? deg(headPoseFromAxisAngle(p.pose)) : "—"),
    row("jaw open", "MediaPipe: the jawOpen score (0-1); SMIRK: the jaw opening parameter (radians)",
      fmt(b.jawOpen), p ? `${fmt(p.jaw[0])} rad` : "—"),
    row("eye closed L / R", "MediaPipe: eyeBlinkLeft / eyeBlinkRight (0-1); SMIRK: the eyelid closures (0-1)",
      pair(b.eyeBlinkLeft, b.eyeBlinkRight), p ? pair(p.eyelid[0], p.eyelid[1]) : "—"),
    row("jawOpen (ARKit)", "MediaPipe: the jawOpen score; SMIRK: the bundle's ARKit map on its parameters (docs/blendshapes.md)",
      fmt(b.jawOpen), fmt(a.jawOpen)),
    row("smile L / R", "MediaPipe: mouthSmileLeft / mouthSmileRight (0-1); SMIRK: the bundle's ARKit map on its expression",
      pair(b.mouthSmileLeft, b.mouthSmileRight), pair(a.mouthSmileLeft, a.mouthSmileRight)),
    row("confidence", "SMIRK's cycle: its re-render read again; higher is better, in (0, 1] (docs/usage.md, Confidence)",
      "—", fmt(rec?.confidence ?? NaN)),
  );
  const top = Object.entries(b).filter(([k]) => !SHOWN.includes(k)).sort((x, y) => y[1] - x[1]).slice(0, 3);
  $("face-readout-top").textContent = top.length ? `Also: ${top.map(([k, v]) => `${k} ${v.toFixed(2)}`).join(", ")}` : "";
  table.classList.toggle("no-mediapipe", !face);
}
