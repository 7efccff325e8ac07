// Validate glTF/GLB files with the Khronos glTF-Validator; prints one JSON report per file.
// Usage: node tools/validate_gltf.mjs FILE...   (exit 1 when any file has errors)
import { readFile } from "node:fs/promises";
import validator from "gltf-validator";

let failed = false;
const reports = [];
for (const path of process.argv.slice(2)) {
  const data = new Uint8Array(await readFile(path));
  const report = await validator.validateBytes(data, { maxIssues: 50 });
  const issues = report.issues;
  reports.push({ path, errors: issues.numErrors, warnings: issues.numWarnings, messages: issues.messages });
  if (issues.numErrors > 0) failed = true;
}
console.log(JSON.stringify(reports));
process.exit(failed ? 1 : 0);
