// Runs a one-graph bpg model in onnxruntime-node (no Python) on the golden inputs and checks
// every output against the golden outputs: node golden.mjs path/to/tests/golden/manifest.json
// Exit status 0 and "golden: ok" when all match within the manifest's tolerance.
import { readFileSync } from "node:fs";
import { dirname, join, resolve } from "node:path";
import ort from "onnxruntime-node";

function readNpy(path) {
  // .npy v1/v2, little-endian float32, C order (what make_golden writes)
  const buf = readFileSync(path);
  if (buf.readUInt8(0) !== 0x93 || buf.toString("latin1", 1, 6) !== "NUMPY") {
    throw new Error(`${path}: not a .npy file`);
  }
  const major = buf.readUInt8(6);
  const headerLen = major === 1 ? buf.readUInt16LE(8) : buf.readUInt32LE(8);
  const start = major === 1 ? 10 : 12;
  const header = buf.toString("latin1", start, start + headerLen);
  if (!header.includes("'descr': '<f4'") || header.includes("'fortran_order': True")) {
    throw new Error(`${path}: expected little-endian float32 in C order, got ${header}`);
  }
  const shape = header.match(/'shape': \(([^)]*)\)/)[1].split(",")
    .map((s) => s.trim()).filter((s) => s.length).map(Number);
  const offset = start + headerLen;
  const count = shape.reduce((a, b) => a * b, 1);
  const data = new Float32Array(buf.buffer.slice(buf.byteOffset + offset,
    buf.byteOffset + offset + 4 * count));
  return { data, shape };
}

const manifestPath = resolve(process.argv[2] ?? "../golden/manifest.json");
const goldenDir = dirname(manifestPath);
const manifest = JSON.parse(readFileSync(manifestPath, "utf8"));
const modelPath = join(goldenDir, "..", "..", manifest.onnx_file);
const session = await ort.InferenceSession.create(modelPath, {
  executionProviders: ["cpu"], intraOpNumThreads: 1, graphOptimizationLevel: "all",
});
const poses = readNpy(join(goldenDir, manifest.inputs.poses));
const rest = readNpy(join(goldenDir, manifest.inputs.rest_offsets));
const expected = Object.fromEntries(Object.entries(manifest.outputs)
  .map(([name, file]) => [name, readNpy(join(goldenDir, file))]));
const perWindow = poses.data.length / manifest.num_windows;
let worst = 0;
for (let i = 0; i < manifest.num_windows; i++) {
  const feeds = {
    poses: new ort.Tensor("float32", poses.data.slice(i * perWindow, (i + 1) * perWindow),
      [1, ...poses.shape.slice(1)]),
    rest_offsets: new ort.Tensor("float32", rest.data, rest.shape),
  };
  const out = await session.run(feeds);
  for (const [name, exp] of Object.entries(expected)) {
    const got = out[name].data;
    const n = got.length;
    for (let k = 0; k < n; k++) {
      const d = Math.abs(got[k] - exp.data[i * n + k]);
      if (!(d <= manifest.tolerance)) {
        console.error(`golden: ${name} window ${i} element ${k}: ${got[k]} vs ${exp.data[i * n + k]}`);
        process.exit(1);
      }
      worst = Math.max(worst, d);
    }
  }
}
console.log(`golden: ok (${manifest.num_windows} windows, ${Object.keys(expected).length} ` +
  `outputs, max abs diff ${worst.toExponential(2)}, onnxruntime-node ${ort.env.versions?.common ?? ""})`);
