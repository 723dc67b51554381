// Reads a recording with @mcap/core, the TypeScript MCAP reader that Foxglove itself uses, through
// its index (the summary), decodes every JSON message, and prints one JSON line: a check that a
// file opens as Foxglove would open it, where the Go `mcap` CLI is not installable (it is not on
// PyPI, npm or Debian). Not part of `make test` (it needs npm); run by hand:
//   cd scripts && npm install --no-save @mcap/core @mcap/nodejs @foxglove/wasm-zstd
//   node mcap_foxglove_check.mjs FILE.mcap
import { McapIndexedReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { open } from "node:fs/promises";
import zstd from "@foxglove/wasm-zstd";
await zstd.isLoaded;
const fh = await open(process.argv[2], "r");
const reader = await McapIndexedReader.Initialize({
  readable: new FileHandleReadable(fh),
  decompressHandlers: { zstd: (buf, size) => zstd.decompress(buf, Number(size)) },
});
const schemas = new Map([...reader.schemasById.values()].map((s) => [s.id, s.name]));
const topics = {};
let n = 0, decodedJson = 0;
for await (const m of reader.readMessages()) {
  const ch = reader.channelsById.get(m.channelId);
  topics[ch.topic] = (topics[ch.topic] ?? 0) + 1;
  if (ch.messageEncoding === "json") { JSON.parse(new TextDecoder().decode(m.data)); decodedJson++; }
  n++;
}
console.log(JSON.stringify({ profile: reader.header.profile, messages: n, decoded_json: decodedJson,
  schemas: [...new Set(schemas.values())].sort(), channels: reader.channelsById.size,
  statistics_messages: Number(reader.statistics?.messageCount ?? -1), topics }));
await fh.close();
