// The demo's "your own weights" panel: FLAME 2020, SMIRK's assets and a checkpoint chosen in the
// page, converted into a bundle by the package (nothing is uploaded), loaded, and saved.

/** Wires the panel to the page: `app` (its Smirk class and state), `$` (by id), `showError`,
 * `loadModel` (a bundle's bytes) and `download`. */
export function setUpOwnWeights({ app, $, showError, loadModel, download }) {
  const files = {}; // role or asset name → File
  const form = $("own-form");
  const status = (t) => { $("own-status").textContent = t; };
  const roleOf = (name) => {
    if (form.querySelector(`input[data-asset="${CSS.escape(name)}"]`)) return name;
    if (/\.pt$/i.test(name)) return "checkpoint";
    if (/\.(pkl|npz)$/i.test(name)) return "flame";
    return null;
  };
  const describe = () => {
    const missing = [...form.querySelectorAll("input[data-role], input[data-asset]")]
      .filter((i) => !files[i.dataset.role || i.dataset.asset])
      .map((i) => i.dataset.asset || (i.dataset.role === "flame" ? "generic_model.pkl" : "SMIRK_em1.pt"));
    status(missing.length ? `Still needed: ${missing.join(", ")}.` : "All eight files chosen.");
  };
  for (const input of form.querySelectorAll("input[data-role], input[data-asset]")) {
    input.addEventListener("change", () => {
      files[input.dataset.role || input.dataset.asset] = input.files[0];
      describe();
    });
  }
  $("own-many").addEventListener("change", (e) => {
    const unknown = [];
    for (const f of e.target.files) {
      const role = roleOf(f.name);
      if (role) files[role] = f;
      else unknown.push(f.name);
    }
    describe();
    if (unknown.length) status(`${$("own-status").textContent} Not used: ${unknown.join(", ")}.`);
  });
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    const assetNames = [...form.querySelectorAll("input[data-asset]")].map((i) => i.dataset.asset);
    const missing = ["flame", ...assetNames].filter((k) => !files[k]);
    if (missing.length) {
      showError(`choose ${missing.map((k) => (k === "flame" ? "generic_model.pkl" : k)).join(", ")}`, "converting your weights");
      return;
    }
    const bytes = async (f) => new Uint8Array(await f.arrayBuffer());
    try {
      $("own-convert").disabled = true;
      status("Reading the files…");
      const assets = {};
      for (const name of assetNames) assets[name] = await bytes(files[name]);
      const input = { flame: await bytes(files.flame), assets, f16: $("own-f16").checked };
      if (files.checkpoint) input.checkpoint = await bytes(files.checkpoint);
      status("Converting (FLAME 2020 and SMIRK_em1.pt take a little while)…");
      const t0 = performance.now();
      const bundle = await app.Smirk.convert(input);
      app.ownBundle = bundle;
      $("own-save").disabled = false;
      status(`Converted in ${((performance.now() - t0) / 1000).toFixed(1)} s: a ${(bundle.length / 1e6).toFixed(1)} MB bundle. Loading it…`);
      await loadModel(bundle);
      status(`Your bundle is loaded (${(bundle.length / 1e6).toFixed(1)} MB). Save it to skip the conversion next time.`);
    } catch (err) {
      status("The conversion failed.");
      showError(err, "converting your weights");
    } finally {
      $("own-convert").disabled = false;
    }
  });
  $("own-save").onclick = () => download(new Blob([app.ownBundle], { type: "application/octet-stream" }), "smirk.bundle");
  $("bundle-input").addEventListener("change", async (e) => {
    const f = e.target.files[0];
    e.target.value = "";
    if (!f) return;
    status(`Loading ${f.name}…`);
    await loadModel(new Uint8Array(await f.arrayBuffer()));
    status(app.smirk && app.source instanceof Uint8Array ? `${f.name} is loaded.` : `${f.name} could not be loaded.`);
  });
}
