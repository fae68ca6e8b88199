"""pymavlink (the reference MAVLink implementation) flies `skylane sim vehicle`.

Connects over TCP, waits for the vehicle's HEARTBEAT and positions, checks that a setpoint
before GUIDED+armed is dropped, sets GUIDED, arms, takes off, moves north-east with
SET_POSITION_TARGET_LOCAL_NED (velocity + yaw, type mask 2503) and lands. Prints one line
per check ("ok <what> <details>") and exits non-zero on the first failure, naming it.
Bounded: every wait has a timeout.

Usage: python3 pymavlink_flight.py tcp:127.0.0.1:PORT
"""
import math
import sys
import time

from pymavlink import mavutil

URL = sys.argv[1]
GUIDED = 4
LAND = 9
VEL_YAW_MASK = 2503


def fail(what):
    print(f"FAIL {what}", flush=True)
    sys.exit(1)


def ok(what):
    print(f"ok {what}", flush=True)


def wait(m, kind, cond=lambda msg: True, timeout=10.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        msg = m.recv_match(type=kind, blocking=True, timeout=0.5)
        if msg is not None and cond(msg):
            return msg
    return None


def ack(m, command, timeout=5.0):
    return wait(m, "COMMAND_ACK", lambda a: a.command == command, timeout)


def drain(m):
    """Drops what is already buffered, so that the next message read is current."""
    while m.recv_match(blocking=False) is not None:
        pass


def local(m, timeout=5.0):
    drain(m)
    return wait(m, "LOCAL_POSITION_NED", timeout=timeout)


def velocity(m, vn, ve, yaw):
    m.mav.set_position_target_local_ned_send(
        0, m.target_system, m.target_component,
        mavutil.mavlink.MAV_FRAME_LOCAL_NED, VEL_YAW_MASK,
        0, 0, 0, vn, ve, 0, 0, 0, 0, yaw, 0)


m = mavutil.mavlink_connection(URL, source_system=255, source_component=190)
hb = m.wait_heartbeat(timeout=20)
if hb is None:
    fail("no HEARTBEAT")
if hb.autopilot != mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA or hb.type != mavutil.mavlink.MAV_TYPE_QUADROTOR:
    fail(f"heartbeat is not an ArduCopter's: {hb}")
ok(f"heartbeat sys={m.target_system} comp={m.target_component} mode={hb.custom_mode} mavlink2={m.WIRE_PROTOCOL_VERSION}")
for kind in ("SYS_STATUS", "ATTITUDE", "GLOBAL_POSITION_INT"):
    if wait(m, kind, timeout=5) is None:
        fail(f"no {kind}")
p0 = local(m)
if p0 is None:
    fail("no LOCAL_POSITION_NED")
ok(f"position n={p0.x:.2f} e={p0.y:.2f} d={p0.z:.2f}")

# A setpoint before GUIDED and armed: ArduCopter drops it; the vehicle must not move.
velocity(m, 1.0, 0.0, 0.0)
time.sleep(1.0)
p = local(m)
if p is None or math.hypot(p.x - p0.x, p.y - p0.y) > 1e-3:
    fail(f"a setpoint before GUIDED moved the vehicle: {p}")
ok("setpoint before GUIDED+armed dropped")

m.set_mode(GUIDED)
if wait(m, "HEARTBEAT", lambda h: h.custom_mode == GUIDED, timeout=5) is None:
    fail("mode GUIDED not shown")
ok("mode GUIDED")

m.arducopter_arm()
a = ack(m, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
if a is None or a.result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
    fail(f"arming: {a}")
m.motors_armed_wait()
ok("armed")

# Arming twice: ArduPilot answers ACCEPTED.
m.arducopter_arm()
a = ack(m, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
if a is None or a.result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
    fail(f"arming twice: {a}")
ok("arming twice accepted")

ALT = 6.0
m.mav.command_long_send(m.target_system, m.target_component,
                        mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, ALT)
a = ack(m, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF)
if a is None or a.result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
    fail(f"take-off: {a}")
up = wait(m, "GLOBAL_POSITION_INT", lambda g: abs(g.relative_alt / 1000.0 - ALT) < 0.1, timeout=20)
if up is None:
    fail("take-off altitude not reached")
ok(f"took off to {up.relative_alt / 1000.0:.2f} m")

# A second take-off while flying: ArduCopter's "can't takeoff again!" is MAV_RESULT_FAILED.
m.mav.command_long_send(m.target_system, m.target_component,
                        mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, ALT + 5)
a = ack(m, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF)
if a is None or a.result != mavutil.mavlink.MAV_RESULT_FAILED:
    fail(f"take-off while flying not refused with FAILED: {a}")
ok("take-off while flying FAILED")

before = local(m)
yaw = math.pi / 4
t0 = time.time()
while time.time() - t0 < 2.0:
    velocity(m, 1.0, 1.0, yaw)
    time.sleep(0.2)
velocity(m, 0.0, 0.0, yaw)
time.sleep(0.5)
after = local(m)
drain(m)
att = wait(m, "ATTITUDE")
dn, de = after.x - before.x, after.y - before.y
if not (1.5 < dn < 2.7 and 1.5 < de < 2.7):
    fail(f"SET_POSITION_TARGET_LOCAL_NED moved it by n={dn:.2f} e={de:.2f}")
if att is None or abs(att.yaw - yaw) > 0.05:
    fail(f"yaw not followed: {att}")
ok(f"moved n={dn:.2f} e={de:.2f} yaw={att.yaw:.3f}")

m.mav.command_long_send(m.target_system, m.target_component,
                        mavutil.mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
a = ack(m, mavutil.mavlink.MAV_CMD_NAV_LAND)
if a is None or a.result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
    fail(f"land: {a}")
down = wait(m, "HEARTBEAT",
            lambda h: not (h.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED) and h.custom_mode == LAND,
            timeout=30)
if down is None:
    fail("did not land and disarm")
ok("landed and disarmed")
