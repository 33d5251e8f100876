// The demo's model facts: which backend and adapter the model runs on, the face model's and the
// weights' short names, the weights' licence, and a link to the bundle's whole manifest (where
// the weights' full description and training history live).

const $ = (id) => document.getElementById(id);
const SHORT = 60;
let manifestUrl = null;

/** A bundle's test fixtures say so in their names: the page then warns of random weights. */
export function isFixture(manifest) {
  const names = [manifest.model?.name, manifest.weights?.name].join(" ");
  return /random|fixture|synthetic/i.test(names);
}

/** The start of a long description: up to its first ": " or " (", at most SHORT characters. */
export function shortName(text) {
  let s = String(text ?? "").trim();
  if (s.length > 40) s = s.split(": ")[0];
  if (s.length > SHORT) s = s.split(" (")[0];
  return s.length > SHORT ? `${s.slice(0, SHORT - 1).trimEnd()}…` : s;
}

/** A licence's verdict: a long one holds it as its shortest ": "-separated part, before or
 * after the reasons ("non-commercial research use only: trained on …"). */
export function shortLicence(text) {
  const s = String(text ?? "").trim();
  if (s.length <= SHORT) return s;
  const parts = s.split(": ").map((p) => p.trim()).filter(Boolean);
  return shortName(parts.reduce((a, b) => (b.length < a.length ? b : a)));
}

/** Which backend and adapter the model runs on, and why not WebGPU when it is not. */
export function showBackend(inst) {
  $("backend").textContent = inst.backend === "webgpu" ? "WebGPU" : "CPU (WebAssembly)";
  $("adapter").textContent = inst.adapterName || "—";
  $("backend-note").textContent = inst.fallbackReason || "—";
  document.body.dataset.backend = inst.backend;
  if (inst.fallbackReason) document.body.dataset.fallback = inst.fallbackReason;
  else delete document.body.dataset.fallback;
}

/** The Face model and Weights lines, and the random-weights warning, for a loaded model. */
export function showModelFacts(inst) {
  const m = inst.manifest;
  const model = $("model-name");
  model.textContent = m.model?.name ? shortName(m.model.name) : "—";
  model.title = m.model?.name || "";
  const dd = $("weights-name");
  if (manifestUrl) URL.revokeObjectURL(manifestUrl);
  manifestUrl = URL.createObjectURL(new Blob([JSON.stringify(m, null, 2)], { type: "application/json" }));
  const link = Object.assign(document.createElement("a"), {
    href: manifestUrl, target: "_blank", rel: "noopener", textContent: "manifest", id: "weights-link",
    title: "The bundle's whole manifest: the weights' full description, training and sources",
  });
  if (m.weights) {
    const name = Object.assign(document.createElement("span"), { id: "weights-short", textContent: shortName(m.weights.name), title: m.weights.name });
    const licence = Object.assign(document.createElement("span"), {
      id: "weights-licence", className: "muted",
      textContent: m.weights.licence ? shortLicence(m.weights.licence) : "licence not stated", title: m.weights.licence || "",
    });
    dd.replaceChildren(name, " · ", licence, " · ", link);
  } else {
    dd.replaceChildren("none (no encoder or renderer weights) · ", link);
  }
  const fixture = isFixture(m);
  $("random-warning").hidden = !fixture;
  dd.classList.toggle("warn-text", fixture);
}
