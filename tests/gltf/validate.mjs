// Validate each .glb given with the Khronos glTF validator: prints each file's counts and its
// messages, exits non-zero if any file has an error (warnings are reported, not failures).
import { readFile } from "node:fs/promises";
import validator from "gltf-validator";

const files = process.argv.slice(2);
if (files.length === 0) {
  console.error("usage: node validate.mjs FILE.glb...");
  process.exit(2);
}
let errors = 0;
for (const file of files) {
  const bytes = new Uint8Array(await readFile(file));
  const report = await validator.validateBytes(bytes, { maxIssues: 100 });
  const { numErrors, numWarnings, numInfos, messages } = report.issues;
  console.log(`${file}: ${numErrors} errors, ${numWarnings} warnings, ${numInfos} infos (validator ${report.validatorVersion})`);
  for (const m of messages) {
    if (m.severity <= 2) console.log(`  [${["error", "warning", "info"][m.severity]}] ${m.code} ${m.pointer ?? ""}: ${m.message}`);
  }
  errors += numErrors;
}
process.exit(errors > 0 ? 1 : 0);
