"""The rclpy peer of the `graspmolmo ros2` tests (test tooling only; graspmolmo never runs Python).

Run inside the network namespace the test makes, beside the node. Publishes the frame the test
wrote into DIR (rgb.raw, depth.raw, frame.json, candidates.json) as a RealSense driver would, asks
tasks, sends each bad input of issue #34 followed by a good request, and writes everything it
received to DIR/peer.json for the test to check. `--bench N`: N round trips of a fresh frame and a
task, each timed from the task's publication to the grasp's arrival.

    python peer.py DIR [--bench N] [--node graspmolmo] [--timeout 120]
"""
import argparse
import json
import os
import sys
import time

import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy, HistoryPolicy, qos_profile_sensor_data
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Pose, PoseArray, PoseStamped
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

ap = argparse.ArgumentParser()
ap.add_argument("dir")
ap.add_argument("--bench", type=int, default=0)
ap.add_argument("--node", default="graspmolmo")
ap.add_argument("--timeout", type=float, default=120.0)
args = ap.parse_args()
D = args.dir
frame = json.load(open(os.path.join(D, "frame.json")))
W, H = frame["width"], frame["height"]
RGB = open(os.path.join(D, "rgb.raw"), "rb").read()
DEPTH = open(os.path.join(D, "depth.raw"), "rb").read()
CANDS = json.load(open(os.path.join(D, "candidates.json")))
FRAME_ID = frame["frame_id"]

rclpy.init()
node = rclpy.create_node("graspmolmo_test_peer")
reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
# Colour best effort (as the RealSense driver's default), depth and camera info reliable: the
# node's best-effort subscriptions take both.
pub_rgb = node.create_publisher(Image, "/camera/color/image_raw", qos_profile_sensor_data)
pub_depth = node.create_publisher(Image, "/camera/aligned_depth_to_color/image_raw", reliable)
pub_info = node.create_publisher(CameraInfo, "/camera/color/camera_info", reliable)
pub_task = node.create_publisher(String, "/graspmolmo/task", reliable)
pub_cands = node.create_publisher(PoseArray, "/graspmolmo/candidates", reliable)

got = {k: [] for k in ("grasp", "ranked", "description", "overlay", "markers", "diagnostics")}
t_arrival = {"grasp": []}


def keep(kind):
    def cb(m):
        got[kind].append(m)
        if kind == "grasp":
            t_arrival["grasp"].append(time.monotonic())
    return cb


node.create_subscription(PoseStamped, "/graspmolmo/grasp", keep("grasp"), reliable)
node.create_subscription(PoseArray, "/graspmolmo/ranked", keep("ranked"), reliable)
node.create_subscription(String, "/graspmolmo/description", keep("description"), reliable)
node.create_subscription(Image, "/graspmolmo/overlay", keep("overlay"), reliable)
node.create_subscription(MarkerArray, "/graspmolmo/markers", keep("markers"), reliable)
node.create_subscription(DiagnosticArray, "/diagnostics", keep("diagnostics"), reliable)


def spin_until(pred, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        rclpy.spin_once(node, timeout_sec=0.05)
    return pred()


def fail(why):
    print("peer: " + why, file=sys.stderr)
    json.dump({"error": why, "log": log}, open(os.path.join(D, "peer.json"), "w"), indent=1)
    sys.exit(1)


log = []
# The node is in the graph with its topics (it loads the model first).
if not spin_until(lambda: args.node in [n for n, _ in node.get_node_names_and_namespaces()], args.timeout):
    fail(f"node {args.node} never appeared in the graph")
ok = spin_until(lambda: pub_task.get_subscription_count() > 0 and pub_rgb.get_subscription_count() > 0
                and pub_cands.get_subscription_count() > 0, 30)
if not ok:
    fail("the node's subscriptions never matched the peer's publishers")
graph = {
    "nodes": [[n, ns] for n, ns in node.get_node_names_and_namespaces()],
    "publishers": sorted([t, ty] for t, ty in node.get_publisher_names_and_types_by_node(args.node, "/")),
    "subscriptions": sorted([t, ty] for t, ty in node.get_subscriber_names_and_types_by_node(args.node, "/")),
}
# Results reach the peer once its subscriptions match the node's publishers.
spin_until(lambda: len(node.get_publishers_info_by_topic("/graspmolmo/grasp")) > 0
           and len(node.get_publishers_info_by_topic("/diagnostics")) > 0, 30)
spin_until(lambda: False, 1.0)


def stamp(offset=0.0):
    ns = time.time_ns() + int(offset * 1e9)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def image(st, w, h, enc, data, step):
    m = Image()
    m.header.stamp = st
    m.header.frame_id = FRAME_ID
    m.width, m.height, m.encoding, m.is_bigendian, m.step = w, h, enc, 0, step
    m.data = data
    return m


def publish_frame(offset=0.0, rgb_encoding="rgb8", depth=None, info=True, candidates=True):
    """One frame, every message with the same stamp; published three times (best effort)."""
    st = stamp(offset)
    if rgb_encoding == "rgb8":
        rgb = image(st, W, H, "rgb8", RGB, W * 3)
    else:  # an encoding the node does not take, with a buffer of its size
        rgb = image(st, W, H, rgb_encoding, RGB[: W * H * 2], W * 2)
    dw, dh, denc, ddata = depth or (W, H, "16UC1", DEPTH)
    bpp = {"16UC1": 2, "32FC1": 4, "8UC3": 3}[denc]
    dmsg = image(st, dw, dh, denc, ddata, dw * bpp)
    ci = CameraInfo()
    ci.header.stamp = st
    ci.header.frame_id = FRAME_ID
    ci.width, ci.height = W, H
    ci.distortion_model = "plumb_bob"
    ci.d = [0.0] * 5
    ci.k = frame["k"]
    ci.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    k = frame["k"]
    ci.p = [k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0]
    pa = PoseArray()
    pa.header.stamp = st
    pa.header.frame_id = FRAME_ID
    for c in (CANDS if candidates is True else candidates or []):
        p = Pose()
        p.position.x, p.position.y, p.position.z = c[0], c[1], c[2]
        p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = c[3], c[4], c[5], c[6]
        pa.poses.append(p)
    for _ in range(3):
        pub_rgb.publish(rgb)
        pub_depth.publish(dmsg)
        if info:
            pub_info.publish(ci)
        if candidates is not None:
            pub_cands.publish(pa)
        spin_until(lambda: False, 0.1)
    spin_until(lambda: False, 0.3)


def ask(task, step, n=1):
    """Publishes `task` n times back to back; waits for n diagnostics (and the grasps of the OK ones)."""
    d0, g0 = len(got["diagnostics"]), len(got["grasp"])
    t0 = time.monotonic()
    for _ in range(n):
        pub_task.publish(String(data=task))
    if not spin_until(lambda: len(got["diagnostics"]) >= d0 + n, args.timeout):
        fail(f"{step}: no diagnostic within {args.timeout} s")
    diags = [d.status[0] for d in got["diagnostics"][d0:d0 + n]]
    n_ok = sum(1 for s in diags if s.level == 0)
    spin_until(lambda: len(got["grasp"]) >= g0 + n_ok and len(got["markers"]) >= g0 + n_ok
               and len(got["overlay"]) >= g0 + n_ok, 10)
    grasps = got["grasp"][g0:]
    entry = {
        "step": step,
        "levels": [int.from_bytes(s.level, "little") if isinstance(s.level, bytes) else int(s.level) for s in diags],
        "messages": [s.message for s in diags],
        "values": [{kv.key: kv.value for kv in s.values} for s in diags],
        "grasps": [[g.pose.position.x, g.pose.position.y, g.pose.position.z, g.pose.orientation.x,
                    g.pose.orientation.y, g.pose.orientation.z, g.pose.orientation.w] for g in grasps],
        "grasp_frames": [g.header.frame_id for g in grasps],
        "seconds": time.monotonic() - t0,
    }
    log.append(entry)
    print(f"peer: {step}: {entry['levels']} {entry['messages']}", file=sys.stderr)
    return entry


if args.bench:
    trips = []
    for i in range(args.bench + 1):
        publish_frame()
        g0 = len(got["grasp"])
        t0 = time.monotonic()
        e = ask("pour me some tea", f"bench-{i}")
        if e["levels"] != [0] or len(t_arrival["grasp"]) <= g0:
            fail(f"bench round {i} was not answered: {e}")
        v = e["values"][0]
        predict_ms = sum(float(v[k]) for k in ("vision_ms", "prefill_ms", "decode_ms", "match_ms"))
        trip_ms = (t_arrival["grasp"][g0] - t0) * 1e3
        if i > 0:  # the first round warms the caches
            trips.append({"round_trip_ms": trip_ms, "predict_ms": predict_ms, "overhead_ms": trip_ms - predict_ms})
    json.dump({"bench": trips, "graph": graph}, open(os.path.join(D, "peer.json"), "w"), indent=1)
    sys.exit(0)

# 1. A task before any camera info came: the error names the camera-info topic.
publish_frame(info=False)
ask("pour me some tea", "missing-camera-info")
# 2. A complete frame: the answer.
publish_frame()
ask("pour me some tea", "good")
# 3. Three tasks in a row on that frame: three answers.
ask("pour me some tea", "three-in-a-row", n=3)
# 4. Each bad input, then a good request.
bad = [
    ("colour-encoding", dict(rgb_encoding="yuv422")),
    ("depth-encoding", dict(depth=(W, H, "8UC3", bytes(W * H * 3)))),
    ("size-mismatch", dict(depth=(W // 2, H // 2, "16UC1", DEPTH[: (W // 2) * (H // 2) * 2]))),
    ("stale-frame", dict(offset=-600.0)),
    ("no-valid-depth", dict(depth=(W, H, "16UC1", bytes(W * H * 2)))),
    ("empty-candidates", dict(candidates=[])),
]
for name, kw in bad:
    publish_frame(**kw)
    ask("pour me some tea", name)
    publish_frame()
    ask("pour me some tea", "good-after-" + name)

last = {k: None for k in ("ranked", "description", "overlay", "markers")}
if got["ranked"]:
    r = got["ranked"][-1]
    last["ranked"] = {"frame_id": r.header.frame_id, "count": len(r.poses),
                      "first": [r.poses[0].position.x, r.poses[0].position.y, r.poses[0].position.z]}
if got["description"]:
    last["description"] = got["description"][-1].data
if got["overlay"]:
    o = got["overlay"][-1]
    last["overlay"] = {"width": o.width, "height": o.height, "encoding": o.encoding, "bytes": len(o.data),
                       "differs": bytes(o.data) != RGB}
if got["markers"]:
    m = got["markers"][-1].markers
    last["markers"] = {"count": len(m), "actions": [x.action for x in m], "types": [x.type for x in m],
                       "frame_id": m[-1].header.frame_id, "text": m[-1].text}
json.dump({"graph": graph, "log": log, "last": last}, open(os.path.join(D, "peer.json"), "w"), indent=1)
node.destroy_node()
rclpy.shutdown()
