// The glTF viewer (gltf.html): loads a .glb with three.js's GLTFLoader (a file input or
// ?src=URL), lists its morph targets with a slider each and plays its first animation.
// body[data-state] says "empty", "loading", "loaded" or "error" (for the e2e test).

import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

const $ = (id) => document.getElementById(id);
const view = $("view");
const renderer = new THREE.WebGLRenderer({ antialias: true });
renderer.setPixelRatio(window.devicePixelRatio);
view.append(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0xeef0f4);
scene.add(new THREE.HemisphereLight(0xffffff, 0x667080, 2.0));
const sun = new THREE.DirectionalLight(0xffffff, 2.0);
sun.position.set(0.5, 1, 2);
scene.add(sun);
const camera = new THREE.PerspectiveCamera(30, 1, 0.001, 100);
camera.position.set(0, 0, 1);
const controls = new OrbitControls(camera, renderer.domElement);
const clock = new THREE.Clock();
let loaded = null; // { root, meshes, mixer, action, defaults }

function fail(e) {
  document.body.dataset.state = "error";
  $("errors").textContent = String(e?.message ?? e);
  console.error(e);
}

function resize() {
  const { clientWidth: w, clientHeight: h } = view;
  renderer.setSize(w, h, false);
  camera.aspect = w / Math.max(h, 1);
  camera.updateProjectionMatrix();
}
new ResizeObserver(resize).observe(view);

/** Point the camera at `object`'s bounds. */
function frame(object) {
  const box = new THREE.Box3().setFromObject(object, true);
  const size = box.getSize(new THREE.Vector3()).length() || 1;
  const center = box.getCenter(new THREE.Vector3());
  controls.target.copy(center);
  camera.position.copy(center).add(new THREE.Vector3(0, 0, size * 1.8));
  camera.near = size / 100;
  camera.far = size * 100;
  camera.updateProjectionMatrix();
  controls.update();
}

/** A slider per morph target of the first morphed mesh; every morphed mesh follows it. */
function sliders(meshes) {
  const box = $("targets");
  box.replaceChildren();
  const first = meshes[0];
  if (!first) return;
  for (const [name, i] of Object.entries(first.morphTargetDictionary)) {
    const label = document.createElement("label");
    const input = Object.assign(document.createElement("input"), {
      type: "range",
      min: name.startsWith("eyelid") ? 0 : -3,
      max: name.startsWith("eyelid") ? 1 : 3,
      step: 0.01,
      value: first.morphTargetInfluences[i],
    });
    input.dataset.index = i;
    const out = document.createElement("output");
    out.value = Number(input.value).toFixed(2);
    input.addEventListener("input", () => {
      for (const m of meshes) m.morphTargetInfluences[i] = Number(input.value);
      out.value = Number(input.value).toFixed(2);
    });
    label.append(Object.assign(document.createElement("span"), { textContent: name }), input, out);
    box.append(label);
  }
}

/** The sliders show the weights the mesh has now (while the animation plays). */
function syncSliders() {
  const m = loaded?.meshes[0];
  if (!m) return;
  for (const input of $("targets").querySelectorAll("input")) {
    const v = m.morphTargetInfluences[Number(input.dataset.index)];
    input.value = v;
    input.nextElementSibling.value = v.toFixed(2);
  }
}

function show(gltf, what) {
  if (loaded) scene.remove(loaded.root);
  const root = gltf.scene;
  const meshes = [];
  let joints = 0;
  root.traverse((o) => {
    if (o.isMesh && o.morphTargetInfluences?.length) meshes.push(o);
    if (o.isSkinnedMesh) joints = Math.max(joints, o.skeleton.bones.length);
    if (o.isMesh) o.material = new THREE.MeshStandardMaterial({ color: 0xd8b49c, roughness: 0.7, side: THREE.DoubleSide });
  });
  scene.add(root);
  let mixer = null;
  let action = null;
  if (gltf.animations.length) {
    mixer = new THREE.AnimationMixer(root);
    action = mixer.clipAction(gltf.animations[0]);
  }
  loaded = { root, meshes, mixer, action, defaults: meshes.map((m) => [...m.morphTargetInfluences]) };
  sliders(meshes);
  frame(root);
  $("play").disabled = !action;
  $("play").checked = false;
  $("reset").disabled = meshes.length === 0;
  const clip = gltf.animations[0];
  $("status").textContent =
    `${what}: ${meshes[0] ? Object.keys(meshes[0].morphTargetDictionary).length : 0} morph targets, ` +
    `${joints} joints, ` + (clip ? `animation of ${clip.duration.toFixed(2)} s` : "no animation");
  $("errors").textContent = "";
  document.body.dataset.state = "loaded";
}

const loader = new GLTFLoader();

function loadBytes(buffer, what) {
  document.body.dataset.state = "loading";
  loader.parse(buffer, "", (gltf) => show(gltf, what), fail);
}

$("file").addEventListener("change", async (e) => {
  const f = e.target.files?.[0];
  if (f) loadBytes(await f.arrayBuffer(), f.name);
});
$("play").addEventListener("change", (e) => {
  if (!loaded?.action) return;
  if (e.target.checked) loaded.action.reset().play();
  else loaded.action.stop();
});
$("reset").addEventListener("click", () => {
  loaded?.meshes.forEach((m, k) => m.morphTargetInfluences.splice(0, Infinity, ...loaded.defaults[k]));
  syncSliders();
});

const src = new URLSearchParams(location.search).get("src");
if (src) {
  document.body.dataset.state = "loading";
  fetch(src)
    .then((r) => (r.ok ? r.arrayBuffer() : Promise.reject(new Error(`${src}: HTTP ${r.status}`))))
    .then((b) => loadBytes(b, src.split("/").pop()), fail);
}

renderer.setAnimationLoop(() => {
  const dt = clock.getDelta();
  if (loaded?.mixer && $("play").checked) {
    loaded.mixer.update(dt);
    syncSliders();
  }
  renderer.render(scene, camera);
});
