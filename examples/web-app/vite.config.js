// Vite serves and bundles smirk-wasm with no plugin: its `new URL("./…", import.meta.url)`
// references to the .wasm files and the default bundle become hashed assets in the build.
// Two options matter:
// - optimizeDeps.exclude: the dev server's pre-bundling (esbuild) would move the package's
//   JavaScript away from its .wasm files and break those URLs; excluded, it is served as is.
// - build.target es2022: the app awaits the model at the top level of its module.
import { defineConfig } from "vite";

export default defineConfig({
  optimizeDeps: { exclude: ["smirk-wasm"] },
  build: { target: "es2022" },
});
