#!/usr/bin/env python3
"""A minimal ground station (pymavlink, MAVLink 2) that finds the vehicle's camera the way QGroundControl
does: wait for a HEARTBEAT of type MAV_TYPE_CAMERA, then MAV_CMD_REQUEST_MESSAGE for CAMERA_INFORMATION and
VIDEO_STREAM_INFORMATION, the legacy MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION, and one request the camera
does not support. Prints `camera-done` after that, then collects STATUSTEXT (reassembling chunks by id)
until one contains --until or --timeout passes, and prints one JSON object with everything it saw.

  gcs.py --to udpout:127.0.0.1:14550 [--until END] [--timeout 20]
"""
import argparse
import json
import os
import sys
import time

os.environ["MAVLINK20"] = "1"  # must precede the pymavlink import
from pymavlink import mavutil  # noqa: E402


def cstr(v):
    if isinstance(v, (bytes, bytearray)):
        v = v.decode("utf-8", "replace")
    if isinstance(v, (list, tuple)):
        v = bytes(v).decode("utf-8", "replace")
    return v.split("\0")[0]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--to", required=True)
    ap.add_argument("--until", default=None)
    ap.add_argument("--timeout", type=float, default=20.0)
    a = ap.parse_args()
    m = mavutil.mavlink_connection(a.to, source_system=255, source_component=190, dialect="ardupilotmega")
    out = {"camera_heartbeat": None, "acks": [], "video_stream_information": [], "camera_information": None,
           "statustext": [], "errors": []}

    def hb():
        m.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    t0 = time.time()
    last_hb = 0.0
    cam = None
    while cam is None and time.time() - t0 < a.timeout:
        if time.time() - last_hb > 0.5:
            hb()
            last_hb = time.time()
        msg = m.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
        if msg is not None and msg.type == mavutil.mavlink.MAV_TYPE_CAMERA:
            cam = (msg.get_srcSystem(), msg.get_srcComponent())
            out["camera_heartbeat"] = {"sys": cam[0], "comp": cam[1], "type": msg.type,
                                       "autopilot": msg.autopilot}
    if cam is None:
        out["errors"].append("no camera HEARTBEAT")
        print(json.dumps(out))
        return 1

    def request(cmd, p1, p2, want):
        m.mav.command_long_send(cam[0], cam[1], cmd, 0, p1, p2, 0, 0, 0, 0, 0)
        got_ack, got = None, None
        t = time.time()
        while time.time() - t < 5 and (got_ack is None or (want and got is None)):
            msg = m.recv_match(blocking=True, timeout=0.2)
            if msg is None:
                continue
            if msg.get_type() == "COMMAND_ACK" and msg.command == cmd:
                got_ack = {"command": msg.command, "result": msg.result, "target_system": msg.target_system,
                           "target_component": msg.target_component, "from_comp": msg.get_srcComponent()}
            elif want and msg.get_type() == want:
                got = msg
        out["acks"].append(got_ack)
        return got

    vsi = request(mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 269, 0, "VIDEO_STREAM_INFORMATION")
    ci = request(mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 259, 0, "CAMERA_INFORMATION")
    legacy = request(2504, 1, 0, "VIDEO_STREAM_INFORMATION")  # MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION
    request(mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 260, 0, None)  # CAMERA_SETTINGS: unsupported
    for v in (vsi, legacy):
        if v is not None:
            out["video_stream_information"].append({
                "uri": cstr(v.uri), "type": v.type, "name": cstr(v.name), "resolution_h": v.resolution_h,
                "resolution_v": v.resolution_v, "framerate": v.framerate, "bitrate": v.bitrate,
                "encoding": getattr(v, "encoding", None), "stream_id": v.stream_id, "count": v.count,
                "flags": v.flags})
    if ci is not None:
        out["camera_information"] = {"vendor": cstr(ci.vendor_name), "model": cstr(ci.model_name),
                                     "resolution_h": ci.resolution_h, "flags": ci.flags}
    print("camera-done", flush=True)

    chunks = {}
    t = time.time()
    while time.time() - t < a.timeout:
        if time.time() - last_hb > 0.5:
            hb()
            last_hb = time.time()
        msg = m.recv_match(type="STATUSTEXT", blocking=True, timeout=0.2)
        if msg is None:
            continue
        key = msg.id if msg.id else ("single", len(out["statustext"]))
        chunks.setdefault(key, {"severity": msg.severity, "parts": {}})["parts"][msg.chunk_seq] = cstr(msg.text)
        parts = chunks[key]["parts"]
        text = "".join(parts[i] for i in sorted(parts))
        # A chunk shorter than 50 bytes (or an unchunked text) ends its text.
        if msg.id == 0 or len(cstr(msg.text)) < 50:
            out["statustext"].append({"severity": chunks[key]["severity"], "text": text, "id": msg.id,
                                      "chunks": len(parts)})
            if a.until and a.until in text:
                break
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
