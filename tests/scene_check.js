// Reads an MCAP recording with the official TypeScript reader (@mcap/core) and validates every message:
// Foxglove scene channels against the @foxglove/schemas package's JSON Schema of their schema name, every
// other JSON channel against the JSON Schema stored on it. Run by tests/test_scene_viewer.py with the
// packages installed (npm) in a temporary folder:
//   node scene_check.js validate FILE.mcap   -> one JSON summary on stdout
//   node scene_check.js schemas              -> {"SceneUpdate": ..., "FrameTransforms": ...} of the package
"use strict";
const fs = require("fs");
const { McapStreamReader } = require("@mcap/core");
const { decompress } = require("fzstd");
const Ajv2020 = require("ajv/dist/2020").default;
const foxglove = require("@foxglove/schemas/jsonschema");

const PACKAGE = { "foxglove.SceneUpdate": foxglove.SceneUpdate, "foxglove.FrameTransforms": foxglove.FrameTransforms };

function validate(path) {
  const reader = new McapStreamReader({
    validateCrcs: true,
    decompressHandlers: { zstd: (buf, size) => decompress(buf, new Uint8Array(Number(size))) },
  });
  reader.append(fs.readFileSync(path));
  const ajv = new Ajv2020({ strict: false, allErrors: false });
  const schemas = new Map(); // schema id -> record
  const channels = new Map(); // channel id -> record
  const validators = new Map(); // channel id -> [validate function, which schema]
  const out = { messages: 0, topics: {}, errors: [], channels: {}, footer: false };
  let rec;
  while ((rec = reader.nextRecord())) {
    if (rec.type === "Schema") schemas.set(rec.id, rec);
    else if (rec.type === "Channel") {
      channels.set(rec.id, rec);
      const s = schemas.get(rec.schemaId);
      const name = s ? s.name : "";
      out.channels[rec.topic] = { schema: name, schemaEncoding: s ? s.encoding : "", messageEncoding: rec.messageEncoding };
      if (PACKAGE[name]) validators.set(rec.id, [ajv.compile(PACKAGE[name]), "@foxglove/schemas"]);
      else if (s && s.encoding === "jsonschema")
        validators.set(rec.id, [ajv.compile(JSON.parse(Buffer.from(s.data).toString("utf8"))), "stored"]);
    } else if (rec.type === "Message") {
      const ch = channels.get(rec.channelId);
      out.messages += 1;
      const t = (out.topics[ch.topic] = out.topics[ch.topic] || { count: 0, validated: 0, against: "" });
      t.count += 1;
      const v = validators.get(rec.channelId);
      if (!v || ch.messageEncoding !== "json") continue;
      const [check, against] = v;
      t.against = against;
      let msg;
      try {
        msg = JSON.parse(Buffer.from(rec.data).toString("utf8"));
      } catch (e) {
        out.errors.push({ topic: ch.topic, error: "not JSON: " + e.message });
        continue;
      }
      if (check(msg)) t.validated += 1;
      else if (out.errors.length < 20) out.errors.push({ topic: ch.topic, error: check.errors });
    } else if (rec.type === "Footer") out.footer = true;
  }
  if (!reader.done()) out.errors.push({ error: "the reader did not reach the end of the file" });
  return out;
}

const [mode, file] = process.argv.slice(2);
if (mode === "validate") process.stdout.write(JSON.stringify(validate(file)));
else if (mode === "schemas")
  process.stdout.write(JSON.stringify({ SceneUpdate: foxglove.SceneUpdate, FrameTransforms: foxglove.FrameTransforms }));
else {
  process.stderr.write("usage: node scene_check.js validate FILE.mcap | schemas\n");
  process.exit(2);
}
