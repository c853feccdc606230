// The receiver's side of the code path (framework/inference/web/packets.py, relay.py): join
// the relay over WebRTC, verify each sender's key grant with the key that signed their
// package, then every packet's tag, drop replayed and late packets, hold the newest code.
"use strict";

export const HEAD = 40;  // "R", version, slot, C (4), frame u32 (4), time f64 (8), pose 6 x f32 (24)
export const TAG = 16;

function hexBytes(hex) { return Uint8Array.from(hex.match(/../g) || [], h => parseInt(h, 16)); }

// A sender's slot follows from its name: its index in the sorted roster (relay.slot_of)
export function slotOf(roster, name) { return Object.keys(roster).sort().indexOf(name); }

export function canonicalGrant(call, participant, keyDigest) {  // packets.grant_message, sorted keys
  return JSON.stringify({call, mac_key_sha256: keyDigest, participant});
}

// One sender as this page sees them: counts, refusals (one line each), the held packet
export class CodeStream {
  constructor(call, halfToFloat) {  // (avatar.js's float16 decoder)
    this.call = new TextEncoder().encode(call); this.half = halfToFloat;
    this.counts = {accepted: 0, late: 0, replayed: 0, forged: 0};
    this.refusals = []; this.seen = []; this.last = null; this.bytes = 0; this.key = null;
  }

  async grant(hello, publicKeyHex) {  // the hello's call key, bound to the package's owner
    const raw = hexBytes(hello.call_key);
    const digest = Array.from(new Uint8Array(await crypto.subtle.digest("SHA-256", raw)),
                              b => b.toString(16).padStart(2, "0")).join("");
    const owner = await crypto.subtle.importKey("raw", hexBytes(publicKeyHex), {name: "Ed25519"},
                                                false, ["verify"]);
    const message = new TextEncoder().encode(
      canonicalGrant(new TextDecoder().decode(this.call), hello.participant, digest));
    if (!await crypto.subtle.verify({name: "Ed25519"}, owner, hexBytes(hello.grant), message))
      throw new Error(`call key of ${hello.participant} refused: its grant is not signed by ` +
                      "the key of their avatar package");
    this.callKey = hello.call_key;
    this.key = await crypto.subtle.importKey("raw", raw, {name: "HMAC", hash: "SHA-256"}, false,
                                             ["sign"]);
  }

  refuse(kind, reason) { this.counts[kind]++; this.refusals.push(reason); return kind; }

  async receive(buffer) {  // "accepted", "late", "replayed" or "forged"
    const data = new Uint8Array(buffer);
    this.bytes += data.length;
    if (!this.key) return this.refuse("forged", "code packet refused: no verified call key");
    if (data.length < HEAD + TAG || data[0] !== 82 || data[1] !== 1 ||
        data.length !== HEAD + 2 * data[3] + TAG)
      return this.refuse("forged", "code packet refused: not a Roundtable code packet");
    const body = data.subarray(0, data.length - TAG);
    const input = new Uint8Array(this.call.length + 1 + body.length);
    input.set(this.call); input.set(body, this.call.length + 1);
    const tag = new Uint8Array(await crypto.subtle.sign("HMAC", this.key, input));
    let diff = 0;
    for (let i = 0; i < TAG; i++) diff |= tag[i] ^ data[body.length + i];
    if (diff) return this.refuse("forged", "code packet refused: forged (its tag does not verify " +
                                           "under the sender's call key)");
    const view = new DataView(data.buffer, data.byteOffset, data.length);
    const frame = view.getUint32(4, true);
    if (this.seen.includes(frame))
      return this.refuse("replayed", `code packet refused: replayed (frame ${frame} was ` +
                                     "already received)");
    if (this.last && frame < this.last.frame) { this.counts.late++; return "late"; }
    const code = Array.from({length: data[3]}, (_, i) => this.half(view.getUint16(HEAD + 2 * i, true)));
    const pose = Array.from({length: 6}, (_, i) => view.getFloat32(16 + 4 * i, true));
    this.last = {frame, time: view.getFloat64(8, true), pose, code, slot: data[2]};
    this.seen = this.seen.concat([frame]).slice(-256);
    this.counts.accepted++;
    return "accepted";
  }
}

// The packets of a relay's bundle (packets.bundle: "B", count, then length byte + packet each)
export function unbundle(buffer) {
  const data = new Uint8Array(buffer), out = [];
  if (data[0] !== 66) throw new Error("code bundle refused: not a bundle of code packets");
  let at = 2;
  for (let i = 0; i < data[1]; i++) {
    const size = data[at];
    if (!size || at + 1 + size > data.length) throw new Error("code bundle refused: a packet runs past its end");
    out.push(data.slice(at + 1, at + 1 + size).buffer);
    at += 1 + size;
  }
  if (at !== data.length) throw new Error("code bundle refused: bytes after its last packet");
  return out;
}

// The offer of pc, set, once it carries every ICE candidate (the relay takes no trickle ICE)
export async function gatheredOffer(pc) {
  await pc.setLocalDescription(await pc.createOffer());
  await new Promise(resolve => {
    if (pc.iceGatheringState === "complete") return resolve();
    pc.onicegatheringstatechange = () => pc.iceGatheringState === "complete" && resolve();
  });
}

// Join the relay as a listener (relay.py: a page holds no owner's key, so it takes no name
// and sends nothing); onHello(hello), onPacket(ArrayBuffer) and onRefuse(reason) hear the
// channel
export async function joinRelay(onHello, onPacket, onRefuse, query) {
  const pc = new RTCPeerConnection();
  const channel = pc.createDataChannel("codes");
  channel.binaryType = "arraybuffer";
  channel.onmessage = event => {
    if (typeof event.data === "string") return onHello(JSON.parse(event.data));
    try { unbundle(event.data).forEach(onPacket); } catch (err) { onRefuse(err.message); }
  };
  await gatheredOffer(pc);
  const reply = await fetch("join" + query, {method: "POST", headers: {"Content-Type": "application/json"},
                                     body: JSON.stringify({sdp: pc.localDescription.sdp})});
  if (!reply.ok) throw new Error("the relay refused to join: " + (await reply.text()).trim());
  const answer = await reply.json();
  await pc.setRemoteDescription({type: "answer", sdp: answer.sdp});
  return {pc, channel, slot: answer.slot};
}
