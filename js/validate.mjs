// Validate glTF/GLB files with the Khronos glTF-Validator; prints one JSON report per file
// (a JSON array) on stdout. Usage: node validate.mjs FILE...
import { readFile } from "node:fs/promises";
import path from "node:path";
import validator from "gltf-validator";

const reports = [];
for (const file of process.argv.slice(2)) {
  const bytes = new Uint8Array(await readFile(file));
  reports.push(await validator.validateBytes(bytes, {
    uri: path.basename(file),
    maxIssues: 200,
    externalResourceFunction: (uri) => Promise.reject(new Error(`external resource ${uri} not allowed`)),
  }));
}
process.stdout.write(JSON.stringify(reports));
