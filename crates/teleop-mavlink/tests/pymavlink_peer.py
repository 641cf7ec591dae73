#!/usr/bin/env python3
"""An independent MAVLink peer for the bridge: a simple autopilot and a ground station.

Run by tests/pymavlink_peer.rs with the bridge listening on 127.0.0.1. The vehicle lives in
the autopilot's local NED frame; the world's boxes come in the bridge's world frame W (z up),
and the collision test turns the vehicle's pose into W by the documented mapping
x_ned = y_w, y_ned = x_w, z_ned = -z_w, yaw_ned = pi/2 - yaw_w.

The autopilot: a first-order vehicle following the bridge's SET_POSITION_TARGET_LOCAL_NED
(time constant TAU_S), ODOMETRY at 50 Hz, HEARTBEAT at 1 Hz. The ground station: a position
setpoint in open space, then the sticks pushed fully forward into the depot's back wall, then
silence. Also sent: garbage datagrams, a frame with a broken CRC, and sticks from another
system, which the bridge must ignore.

Asserts (exit status 1 with the reason on failure) and prints one JSON line of figures.
"""

import argparse
import json
import math
import os
import socket
import sys
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

TAU_S = 0.3
MAX_SPEED_M_S = 2.0
SIM_HZ = 100.0
ODOMETRY_HZ = 50.0
STICKS_HZ = 20.0
BODY_HALF_M = (0.19, 0.19, 0.12)  # the RMF-Owl's body box, half extents (x, y, z)

# The script, s since the start.
OPEN_SPACE_FROM_S, OPEN_SPACE_TO_S = 1.0, 3.0
STICKS_FROM_S, STICKS_TO_S = 3.0, 8.5
END_S = 10.0


def fail(reason, figures):
    figures["failure"] = reason
    print(json.dumps(figures))
    sys.exit(1)


def wrap(a):
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def load_world(path):
    """The world's boxes and upright cylinders, kept in the world frame W (the collision test
    turns the vehicle's NED pose into W): (kind, centre_w, ...)."""
    with open(path) as f:
        objects = json.load(f)
    out = []
    for o in objects:
        centre = tuple(o["center_w"])
        if o["kind"] == "box":
            out.append(("box", centre, tuple(o["half_extents_m"]), o["yaw_w_rad"]))
        elif o["kind"] == "cylinder":
            out.append(("cylinder", centre, o["radius_m"], o["half_height_m"]))
    return out


def box_corners_xy_w(cx_w, cy_w, hx, hy, yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return [(cx_w + c * dx - s * dy, cy_w + s * dx + c * dy)
            for dx, dy in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))]


def separated(poly_a, poly_b):
    """Separating axis test of two convex polygons (lists of 2D corners)."""
    for poly in (poly_a, poly_b):
        n = len(poly)
        for i in range(n):
            (x1, y1), (x2, y2) = poly[i], poly[(i + 1) % n]
            ax, ay = y2 - y1, x1 - x2
            pa = [ax * x + ay * y for x, y in poly_a]
            pb = [ax * x + ay * y for x, y in poly_b]
            if max(pa) < min(pb) or max(pb) < min(pa):
                return True
    return False


def collides(world, p_ned, yaw_ned):
    """The vehicle's body box (yawed) at a NED pose against the world."""
    # Work in the world's own horizontal axes (x_w = y_ned, y_w = x_ned), heading
    # yaw_w = pi/2 - yaw_ned, z up = -z_ned.
    vx_w, vy_w, vz_w = p_ned[1], p_ned[0], -p_ned[2]
    body = box_corners_xy_w(vx_w, vy_w, BODY_HALF_M[0], BODY_HALF_M[1], math.pi / 2 - yaw_ned)
    for o in world:
        cx_w, cy_w, cz_w = o[1]
        if o[0] == "box":
            hx, hy, hz = o[2]
            if abs(vz_w - cz_w) > hz + BODY_HALF_M[2]:
                continue
            if not separated(body, box_corners_xy_w(cx_w, cy_w, hx, hy, o[3])):
                return True
        else:
            r, hh = o[2], o[3]
            if abs(vz_w - cz_w) > hh + BODY_HALF_M[2]:
                continue
            # Circle against the body rectangle: distance from the centre to the rectangle.
            c, s = math.cos(math.pi / 2 - yaw_ned), math.sin(math.pi / 2 - yaw_ned)
            dx, dy = cx_w - vx_w, cy_w - vy_w
            lx, ly = c * dx + s * dy, -s * dx + c * dy
            qx = max(abs(lx) - BODY_HALF_M[0], 0.0)
            qy = max(abs(ly) - BODY_HALF_M[1], 0.0)
            if math.hypot(qx, qy) < r:
                return True
    return False


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--autopilot-port", type=int, required=True)
    ap.add_argument("--gcs-port", type=int, required=True)
    ap.add_argument("--world", required=True, help="JSON of the world's boxes and cylinders")
    ap.add_argument("--start-ned", type=float, nargs=3, required=True)
    ap.add_argument("--start-yaw-ned", type=float, required=True)
    ap.add_argument("--wall-y-ned", type=float, required=True,
                    help="NED y of the wall face the sticks push towards (west: less)")
    args = ap.parse_args()
    world = load_world(args.world)

    autopilot = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{args.autopilot_port}", source_system=1, source_component=1)
    gcs = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{args.gcs_port}", source_system=255, source_component=190)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    intruder = mavlink2.MAVLink(None, srcSystem=42, srcComponent=1)

    p = list(args.start_ned)
    yaw = args.start_yaw_ned
    sp = None  # the newest setpoint: (t, x, y, z, yaw)
    setpoints = []
    texts = []
    obstacles = []  # (t, distance to the wall along the west sector by the peer's truth, cm read)
    collisions = 0
    closest_to_wall = float("inf")
    open_target = (p[0], p[1] - 0.4, p[2], yaw)  # 0.4 m west, towards the wall
    figures = {}

    t0 = time.monotonic()
    next_sim = next_odom = next_hb = next_sticks = 0.0
    while True:
        t = time.monotonic() - t0
        if t > END_S:
            break
        # Receive the bridge's traffic.
        for conn in (autopilot, gcs):
            while True:
                m = conn.recv_match(blocking=False)
                if m is None:
                    break
                kind = m.get_type()
                if kind == "SET_POSITION_TARGET_LOCAL_NED" and conn is autopilot:
                    if m.coordinate_frame != mavlink2.MAV_FRAME_LOCAL_NED:
                        fail(f"setpoint frame {m.coordinate_frame}", figures)
                    if m.type_mask & 0b111:
                        fail(f"setpoint ignores its position: mask {m.type_mask}", figures)
                    sp = (t, m.x, m.y, m.z, m.yaw)
                    setpoints.append(sp)
                elif kind == "OBSTACLE_DISTANCE" and conn is autopilot:
                    if m.frame != mavlink2.MAV_FRAME_LOCAL_NED or m.increment != 5:
                        fail(f"OBSTACLE_DISTANCE frame {m.frame}, increment {m.increment}", figures)
                    # Sector 54 points west (270° clockwise from north): at the wall.
                    obstacles.append((t, p[1] - args.wall_y_ned, m.distances[54] / 100.0))
                elif kind == "STATUSTEXT" and conn is gcs:
                    texts.append((t, m.text))
        if t >= next_hb:
            next_hb += 1.0
            autopilot.mav.heartbeat_send(
                mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
                mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6 << 16, mavlink2.MAV_STATE_ACTIVE)
            gcs.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            # Faults the bridge must count and ignore: garbage, a broken CRC, an unknown
            # message id, and another system's sticks (full backwards).
            raw.sendto(b"\x00\x13\x37not mavlink", ("127.0.0.1", args.gcs_port))
            good = intruder.manual_control_encode(1, 0, 0, 500, 0, 0).pack(intruder)
            broken = bytearray(good)
            broken[-1] ^= 0xFF
            raw.sendto(bytes(broken), ("127.0.0.1", args.gcs_port))
            unknown = bytearray(good)
            unknown[7:10] = (0xDE, 0xBC, 0x0A)
            raw.sendto(bytes(unknown), ("127.0.0.1", args.gcs_port))
        if OPEN_SPACE_FROM_S <= t < STICKS_TO_S and t >= next_sticks:
            next_sticks = t + 1.0 / STICKS_HZ
            other = intruder.manual_control_encode(1, -1000, 0, 500, 0, 0).pack(intruder)
            raw.sendto(other, ("127.0.0.1", args.gcs_port))
            if t < OPEN_SPACE_TO_S:
                x, y, z, yw = open_target
                gcs.mav.set_position_target_local_ned_send(
                    int(t * 1000), 1, 1, mavlink2.MAV_FRAME_LOCAL_NED, 0b100111111000,
                    x, y, z, 0, 0, 0, 0, 0, 0, yw, 0)
            elif t >= STICKS_FROM_S:
                gcs.mav.manual_control_send(1, 1000, 0, 500, 0, 0)
        # The vehicle.
        if t >= next_sim:
            dt = 1.0 / SIM_HZ
            next_sim += dt
            if sp is not None:
                v = [(sp[1 + i] - p[i]) / TAU_S for i in range(3)]
                speed = math.sqrt(sum(c * c for c in v))
                if speed > MAX_SPEED_M_S:
                    v = [c * MAX_SPEED_M_S / speed for c in v]
                p = [p[i] + v[i] * dt for i in range(3)]
                yaw = wrap(yaw + wrap(sp[4] - yaw) * dt / TAU_S)
            if collides(world, p, yaw):
                collisions += 1
            closest_to_wall = min(closest_to_wall, p[1] - BODY_HALF_M[0] - args.wall_y_ned)
        if t >= next_odom:
            next_odom += 1.0 / ODOMETRY_HZ
            # Velocity in body FRD (as PX4 sends it): the NED velocity turned by -yaw.
            if sp is not None:
                vn = [(sp[1 + i] - p[i]) / TAU_S for i in range(3)]
            else:
                vn = [0.0, 0.0, 0.0]
            c, s = math.cos(yaw), math.sin(yaw)
            v_frd = (c * vn[0] + s * vn[1], -s * vn[0] + c * vn[1], vn[2])
            q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
            autopilot.mav.odometry_send(
                int(t * 1e6), mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD,
                p[0], p[1], p[2], q, v_frd[0], v_frd[1], v_frd[2], 0, 0, 0,
                [float("nan")] * 21, [float("nan")] * 21, 0, mavlink2.MAV_ESTIMATOR_TYPE_VIO, 100)
        time.sleep(0.002)

    # The figures.
    duration = setpoints[-1][0] - setpoints[0][0] if len(setpoints) > 1 else 0.0
    rate = (len(setpoints) - 1) / duration if duration > 0 else 0.0
    gaps = [b[0] - a[0] for a, b in zip(setpoints, setpoints[1:])]
    open_sp = [s for s in setpoints if OPEN_SPACE_FROM_S + 0.3 <= s[0] < OPEN_SPACE_TO_S]
    open_err = max((max(abs(s[1] - open_target[0]), abs(s[2] - open_target[1]),
                        abs(s[3] - open_target[2]), abs(wrap(s[4] - open_target[3])))
                    for s in open_sp), default=float("inf"))
    wall_sp = [s for s in setpoints if STICKS_FROM_S <= s[0] < STICKS_TO_S]
    closest_setpoint = min((s[2] - BODY_HALF_M[0] - args.wall_y_ned for s in wall_sp),
                           default=float("inf"))
    pushed = min((s[2] for s in wall_sp), default=0.0)
    hold_sp = [s for s in setpoints if s[0] >= STICKS_TO_S + 0.6]
    hold_spread = max((math.dist(s[1:4], hold_sp[0][1:4]) for s in hold_sp), default=float("inf"))
    lost = [tx for tx in texts if "operator link lost" in tx[1]]
    near_wall = [o for o in obstacles if o[0] >= STICKS_FROM_S and o[1] < 1.5]
    obstacle_err = max((abs(o[2] - o[1]) for o in near_wall), default=float("inf"))
    obstacle_rate = len(obstacles) / (obstacles[-1][0] - obstacles[0][0]) if len(obstacles) > 1 else 0.0
    figures = {
        "setpoints": len(setpoints),
        "rate_hz": round(rate, 2),
        "max_gap_s": round(max(gaps, default=float("inf")), 3),
        "open_space_max_error": open_err,
        "closest_setpoint_to_wall_m": round(closest_setpoint, 3),
        "closest_vehicle_to_wall_m": round(closest_to_wall, 3),
        "westmost_setpoint_y_ned": round(pushed, 3),
        "collisions": collisions,
        "obstacle_distance_hz": round(obstacle_rate, 2),
        "obstacle_distance_west_max_error_m": round(obstacle_err, 3),
        "hold_setpoints": len(hold_sp),
        "hold_spread_m": hold_spread,
        "operator_lost_text_after_s": round(lost[0][0] - STICKS_TO_S, 3) if lost else None,
        "texts": [tx[1] for tx in texts],
    }
    if rate < 20.0:
        fail(f"setpoint rate {rate:.1f} Hz < 20 Hz", figures)
    if max(gaps, default=1.0) > 0.5:
        fail("a gap of more than 0.5 s between setpoints (PX4 leaves offboard)", figures)
    if not open_sp or open_err > 1e-4:
        fail("the open-space setpoint was not passed untouched", figures)
    if collisions:
        fail("the vehicle collided with the world", figures)
    if closest_setpoint < 0.0:
        fail("a setpoint put the body into the wall", figures)
    if pushed > open_target[1] - 0.3:
        fail("the sticks did not move the setpoints towards the wall", figures)
    if obstacle_rate < 5.0 or not near_wall or obstacle_err > 0.2:
        fail("OBSTACLE_DISTANCE did not show the wall to the west within 0.2 m", figures)
    if not lost or lost[0][0] - STICKS_TO_S > 0.5 + 0.2:
        fail("no 'operator link lost' STATUSTEXT within 0.7 s of the sticks stopping", figures)
    if len(hold_sp) < 10 or hold_spread > 1e-6:
        fail("the setpoints did not hold still after the sticks stopped", figures)
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
