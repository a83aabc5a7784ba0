// Decodes the EXT_meshopt_compression buffer views of glb files with meshoptimizer's own
// decoder (npm meshoptimizer) into plain glbs: `node decode_meshopt.mjs IN OUT [IN OUT …]`.
// The decoded file holds one buffer (the GLB chunk) and no meshopt extension, so the glTF
// validator checks its accessors and a plain parser reads it (the validator does not
// know the extension).
import fs from "node:fs";
import { MeshoptDecoder } from "meshoptimizer/decoder";

function chunks(glb) {
  const u32 = (o) => glb.readUInt32LE(o);
  if (glb.toString("latin1", 0, 4) !== "glTF" || u32(4) !== 2) throw new Error("not a glb 2.0");
  const jsonLen = u32(12);
  const json = JSON.parse(glb.toString("utf8", 20, 20 + jsonLen));
  const rest = 20 + jsonLen;
  const bin = rest < glb.length ? glb.subarray(rest + 8, rest + 8 + u32(rest)) : Buffer.alloc(0);
  return [json, bin];
}

function pad(buf, to, fill) {
  const n = Math.ceil(buf.length / to) * to - buf.length;
  return n ? Buffer.concat([buf, Buffer.alloc(n, fill)]) : buf;
}

function decode(glb) {
  const [json, bin] = chunks(glb);
  const parts = [];
  let length = 0;
  const append = (bytes) => {
    const offset = length;
    const padded = pad(Buffer.from(bytes), 8, 0);
    parts.push(padded);
    length += padded.length;
    return offset;
  };
  for (const view of json.bufferViews || []) {
    const m = view.extensions && view.extensions.EXT_meshopt_compression;
    let bytes;
    if (m) {
      if (m.buffer !== 0) throw new Error("compressed data outside the GLB buffer");
      const source = new Uint8Array(bin.buffer, bin.byteOffset + (m.byteOffset || 0), m.byteLength);
      const target = new Uint8Array(m.count * m.byteStride);
      MeshoptDecoder.decodeGltfBuffer(target, m.count, m.byteStride, source, m.mode, m.filter);
      bytes = target;
      delete view.extensions.EXT_meshopt_compression;
      if (Object.keys(view.extensions).length === 0) delete view.extensions;
    } else {
      if (view.buffer !== 0) throw new Error("an uncompressed view outside the GLB buffer");
      bytes = bin.subarray(view.byteOffset || 0, (view.byteOffset || 0) + view.byteLength);
    }
    view.buffer = 0;
    view.byteOffset = append(bytes);
    view.byteLength = bytes.length;
  }
  const strip = (list) => list && list.filter((e) => e !== "EXT_meshopt_compression");
  json.extensionsUsed = strip(json.extensionsUsed);
  json.extensionsRequired = strip(json.extensionsRequired);
  if (json.extensionsRequired && json.extensionsRequired.length === 0) delete json.extensionsRequired;
  const newBin = Buffer.concat(parts);
  if (json.buffers) json.buffers = [{ byteLength: newBin.length }];
  const jsonBytes = pad(Buffer.from(JSON.stringify(json)), 4, 0x20);
  const head = Buffer.alloc(20);
  const total = 20 + jsonBytes.length + (newBin.length ? 8 + newBin.length : 0);
  head.write("glTF", 0, "latin1");
  head.writeUInt32LE(2, 4);
  head.writeUInt32LE(total, 8);
  head.writeUInt32LE(jsonBytes.length, 12);
  head.write("JSON", 16, "latin1");
  const out = [head, jsonBytes];
  if (newBin.length) {
    const binHead = Buffer.alloc(8);
    binHead.writeUInt32LE(newBin.length, 0);
    binHead.write("BIN\0", 4, "latin1");
    out.push(binHead, newBin);
  }
  return Buffer.concat(out);
}

async function main() {
  await MeshoptDecoder.ready;
  const args = process.argv.slice(2);
  if (args.length % 2) throw new Error("usage: decode_meshopt.mjs IN OUT [IN OUT …]");
  for (let i = 0; i < args.length; i += 2) {
    fs.writeFileSync(args[i + 1], decode(fs.readFileSync(args[i])));
  }
}

main().catch((e) => {
  console.error(e);
  process.exit(2);
});
