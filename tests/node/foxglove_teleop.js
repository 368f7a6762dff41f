// A Foxglove operator that is not ours: Foxglove's own `@foxglove/ws-protocol` client over the
// `ws` package, as Foxglove's Teleop and Publish panels use it. It connects to the clinic's
// live view with the login cookie, checks that the server offers `clientPublish`, advertises
// `/<robot>/clicked_point` (json) and streams targets at 20 Hz, advertises `/<robot>/cmd_vel`
// under the ROS 1 name `geometry_msgs/Twist` in cdr and jogs at 5 Hz (the robot wants 20 Hz:
// a warning is due), sends a message that is not a PointStamped and one in a frame the robot
// has not, advertises a topic the robot has not, then unadvertises everything and closes.
//
// Usage: node foxglove_teleop.js WS_URL COOKIE ROBOT X Y
// Prints one JSON object: the server's capabilities, every status message, what was sent.
// Any failure: one line on standard error, exit status 1, never a hang.

const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");

const [url, cookie, robot, xs, ys] = process.argv.slice(2);
const [x, y] = [Number(xs), Number(ys)];
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
setTimeout(() => {
  console.error("no answer within 60 s");
  process.exit(1);
}, 60000);

function twistCdr(vx, vy) {
  const b = Buffer.alloc(52);
  b.writeUInt32BE(0x00010000, 0);
  [vx, vy, 0, 0, 0, 0].forEach((v, i) => b.writeDoubleLE(v, 4 + 8 * i));
  return new Uint8Array(b);
}

async function main() {
  const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL], { headers: { Cookie: cookie } });
  const client = new FoxgloveClient({ ws });
  const statuses = [];
  client.on("status", (s) => statuses.push({ level: s.level, message: s.message }));
  const info = await new Promise((resolve, reject) => {
    client.on("serverInfo", resolve);
    client.on("error", reject);
  });
  const sent = { targets: 0, jogs: 0, bad: 0 };
  if (!info.capabilities.includes("clientPublish")) {
    throw new Error(`no clientPublish in ${JSON.stringify(info.capabilities)}`);
  }
  const point = client.advertise({
    topic: `/${robot}/clicked_point`,
    encoding: "json",
    schemaName: "geometry_msgs/msg/PointStamped",
  });
  await sleep(300);
  const enc = new TextEncoder();
  for (let i = 0; i < 60; i++) {
    const msg = { header: { stamp: { sec: 0, nanosec: 0 }, frame_id: `${robot}/base_link` }, point: { x, y, z: 0 } };
    client.sendMessage(point, enc.encode(JSON.stringify(msg)));
    sent.targets++;
    await sleep(50);
  }
  client.sendMessage(point, enc.encode(JSON.stringify({ point: { x: "far" } })));
  sent.bad++;
  // Decodes, so the clinic relays it; the robot refuses a frame it has not (a status comes back).
  client.sendMessage(point, enc.encode(JSON.stringify({ header: { frame_id: "map" }, point: { x, y, z: 0 } })));
  sent.wrongFrame = 1;
  const jog = client.advertise({ topic: `/${robot}/cmd_vel`, encoding: "cdr", schemaName: "geometry_msgs/Twist" });
  await sleep(100);
  for (let i = 0; i < 8; i++) {
    client.sendMessage(jog, twistCdr(0.0, 0.004));
    sent.jogs++;
    await sleep(200);
  }
  client.advertise({ topic: `/${robot}/no_such_topic`, encoding: "json", schemaName: "geometry_msgs/msg/Twist" });
  await sleep(500);
  client.unadvertise(jog);
  client.unadvertise(point);
  await sleep(300);
  client.close();
  return { capabilities: info.capabilities, supportedEncodings: info.supportedEncodings, statuses, sent };
}

main().then(
  (out) => {
    console.log(JSON.stringify(out));
    process.exit(0);
  },
  (e) => {
    console.error(String(e && e.stack ? e.stack : e).replace(/\n/g, " | "));
    process.exit(1);
  },
);
