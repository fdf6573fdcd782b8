// Count messages per topic of an MCAP file with the reference TypeScript library.
//
// usage: node count.mjs FILE.mcap
// prints one JSON object:
//   {"indexed": {topic: n}, "stream": {topic: n}, "json_errors": n,
//    "schemas": {topic: schemaName}, "attachments": {name: mediaType},
//    "metadata": {name: {key: value}}}
// "indexed" comes from McapIndexedReader (summary + chunk/message indexes),
// "stream" from McapStreamReader (linear scan); both decompress with @mcap/support.
import { open } from "node:fs/promises";

import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { loadDecompressHandlers } from "@mcap/support";

const path = process.argv[2];
if (!path) {
  console.error("usage: node count.mjs FILE.mcap");
  process.exit(2);
}

const decompressHandlers = await loadDecompressHandlers();
const textDecoder = new TextDecoder();
const fh = await open(path, "r");

/** @type {import("@mcap/core").McapTypes.IReadable} */
const readable = {
  size: async () => BigInt((await fh.stat()).size),
  read: async (offset, size) => {
    const buf = new Uint8Array(Number(size));
    let done = 0;
    while (done < buf.length) {
      const { bytesRead } = await fh.read(buf, done, buf.length - done, Number(offset) + done);
      if (bytesRead === 0) throw new Error(`short read at ${Number(offset) + done}`);
      done += bytesRead;
    }
    return buf;
  },
};

const result = { indexed: {}, stream: {}, json_errors: 0, schemas: {}, attachments: {}, metadata: {} };
try {
  const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
  for (const channel of reader.channelsById.values()) {
    result.schemas[channel.topic] = reader.schemasById.get(channel.schemaId)?.name ?? "";
  }
  for await (const message of reader.readMessages({ validateCrcs: true })) {
    const topic = reader.channelsById.get(message.channelId).topic;
    result.indexed[topic] = (result.indexed[topic] ?? 0) + 1;
    try {
      JSON.parse(textDecoder.decode(message.data));
    } catch {
      result.json_errors += 1;
    }
  }
  for await (const attachment of reader.readAttachments()) {
    result.attachments[attachment.name] = attachment.mediaType;
  }
  for await (const metadata of reader.readMetadata()) {
    result.metadata[metadata.name] = Object.fromEntries(metadata.metadata);
  }

  const whole = await fh.readFile();
  const stream = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  stream.append(new Uint8Array(whole.buffer, whole.byteOffset, whole.byteLength));
  const topics = new Map();
  for (let record; (record = stream.nextRecord()); ) {
    if (record.type === "Channel") {
      topics.set(record.id, record.topic);
    } else if (record.type === "Message") {
      const topic = topics.get(record.channelId);
      result.stream[topic] = (result.stream[topic] ?? 0) + 1;
    }
  }
  if (!stream.done()) throw new Error("stream reader did not reach the footer");
} finally {
  await fh.close();
}
console.log(JSON.stringify(result));
