"""Simulated six-legged millirobot (MuJoCo C engine) that speaks the bridge protocol.

    python -m gralb_jax.robot sim --port 9000 --condition carpet [--speed 1] [--seed 0]

The robot: a 10 x 4 cm, 40 g body with three legs per side. Each leg is a two-spoke wheel-leg on a
hinge; one DC motor per side drives that side's three legs, coupled by joint equality constraints,
in an alternating-tripod phase (left front, left rear and right middle together). A PID loop at
1 kHz tracks each side's velocity setpoint (rad/s) through a DC-motor model (voltage limited by a
battery that sags under load and drains over time). It reports the 24-dimensional state of
`protocol.STATE_FIELDS` at `--state-hz` (default 50 Hz) with motion-capture noise, applies the
newest SETPOINT, stops on STOP, and stops by itself when no SETPOINT arrives for 0.5 s.

Conditions (`CONDITIONS`): the training terrains carpet, styrofoam and turf (friction and contact
compliance); and, on carpet, a 10 degree slope, a missing right-middle leg, a pose-estimation bias
(yaw off by 0.35 rad and position by 3 cm), and a pulled 30 g payload on an 8 cm string.
"""

from __future__ import annotations

import dataclasses
import time

import mujoco
import numpy as np

from gralb_jax.envs.millirobot import SETPOINT_LIMITS
from gralb_jax.errors import GralbError, did_you_mean
from gralb_jax.robot import protocol as P
from gralb_jax.robot.transport import open_transport

DT = 0.001  # physics and PID rate
LEG_RADIUS = 0.022
WATCHDOG_S = 0.5


@dataclasses.dataclass(frozen=True)
class Condition:
    description: str
    friction: float = 0.9
    solref: tuple = (0.01, 1.0)  # floor contact time constant and damping ratio: compliance
    slope_deg: float = 0.0
    missing_leg: bool = False
    pose_bias: tuple = (0.0, 0.0, 0.0)  # reported (x, y, yaw) minus true
    payload_kg: float = 0.0


CONDITIONS = {
    "carpet": Condition("carpet: high friction, moderately soft"),
    "styrofoam": Condition("styrofoam: low friction, stiff", friction=0.45, solref=(0.004, 1.0)),
    "turf": Condition("turf: very compliant and bouncy", friction=1.1, solref=(0.03, 0.4)),
    "slope": Condition("carpet tilted 10 degrees (uphill along +x)", slope_deg=10.0),
    "missing_leg": Condition("carpet, right middle leg missing", missing_leg=True),
    "pose_error": Condition("carpet, pose estimate biased by 0.35 rad yaw and 3 cm", pose_bias=(0.03, -0.03, 0.35)),
    "payload": Condition("carpet, pulling a 30 g payload", payload_kg=0.03),
}
TRAIN_TERRAINS = ("carpet", "styrofoam", "turf")


def _leg(name: str, x: float, y: float, phase: float) -> str:
    spoke = LEG_RADIUS
    c, s = np.cos(phase / 2), np.sin(phase / 2)
    return f"""
      <body name="{name}" pos="{x} {y} 0" quat="{c} 0 {s} 0">
        <joint name="{name}" type="hinge" axis="0 1 0" damping="2e-5" armature="1e-6"/>
        <geom name="{name}_a" type="capsule" fromto="0 0 0 0 0 {-spoke}" size="0.003" mass="0.001"/>
        <geom name="{name}_b" type="capsule" fromto="0 0 0 0 0 {spoke}" size="0.003" mass="0.001"/>
      </body>"""


def build_xml(payload: bool) -> str:
    legs, eqs = [], []
    for side, y in (("l", 0.028), ("r", -0.028)):
        for pos, x in (("f", 0.038), ("m", 0.0), ("b", -0.038)):
            # Alternating tripods: a quarter turn apart (two spokes: half a stride).
            phase = (np.pi / 2) * ((pos == "m") ^ (side == "r"))
            legs.append(_leg(f"{side}{pos}", x, y, phase))
        eqs += [f'<joint joint1="{side}m" joint2="{side}f" polycoef="0 1 0 0 0"/>',
                f'<joint joint1="{side}b" joint2="{side}f" polycoef="0 1 0 0 0"/>']
    payload_xml = tendon_xml = ""
    if payload:
        payload_xml = """
    <body name="payload" pos="-0.16 0 0.012">
      <freejoint/>
      <geom name="payload" type="box" size="0.015 0.015 0.01" mass="0.03" rgba="0.8 0.6 0.2 1"/>
      <site name="payload_hook" pos="0.015 0 0"/>
    </body>"""
        tendon_xml = """
  <tendon>
    <spatial name="string" limited="true" range="0 0.09" width="0.001">
      <site site="hook"/><site site="payload_hook"/>
    </spatial>
  </tendon>"""
    return f"""
<mujoco model="millirobot">
  <option timestep="{DT}" integrator="implicitfast" cone="elliptic"/>
  <default><geom condim="3" friction="0.9 0.005 0.0001" solref="0.01 1"/></default>
  <worldbody>
    <light pos="0 0 2"/>
    <geom name="floor" type="plane" size="20 20 0.1" rgba="0.5 0.5 0.5 1"/>
    <body name="torso" pos="0 0 0.03">
      <freejoint name="root"/>
      <geom name="torso" type="box" size="0.05 0.018 0.008" mass="0.034" rgba="0.2 0.3 0.8 1"/>
      <site name="hook" pos="-0.05 0 0"/>
      {''.join(legs)}
    </body>{payload_xml}
  </worldbody>{tendon_xml}
  <equality>{''.join(eqs)}</equality>
  <actuator>
    <motor name="left" joint="lf" gear="1" ctrllimited="true" ctrlrange="-0.02 0.02"/>
    <motor name="right" joint="rf" gear="1" ctrllimited="true" ctrlrange="-0.02 0.02"/>
  </actuator>
</mujoco>"""


class MillirobotSim:
    """The simulated robot in-process: `reset`, `set_setpoint`, `advance(seconds)`, `state()`.

    Motor (per side, at the leg): torque = K_T (V - K_E w) / R, V = PID output limited to the
    battery voltage. Battery: 4.0 V drained 0.1 V per 10 min of running, sagging 0.5 ohm x current.
    """

    K_E = 0.15  # V per rad/s of the leg (after the gearbox)
    K_T = 0.15  # N m per A at the leg
    R = 12.0  # ohm
    KP, KI = 0.8, 6.0  # a PI loop: the motor model needs no derivative term

    def __init__(self, condition: str = "carpet", seed: int = 0):
        if condition not in CONDITIONS:
            raise GralbError(f"unknown condition {condition!r}{did_you_mean(condition, CONDITIONS)}; "
                             f"choose from {list(CONDITIONS)}")
        self.name, self.cond = condition, CONDITIONS[condition]
        self.model = mujoco.MjModel.from_xml_string(build_xml(payload=self.cond.payload_kg > 0))
        m, c = self.model, self.cond
        floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        m.geom_friction[floor, 0] = c.friction
        m.geom_solref[floor] = c.solref
        m.geom_solmix[floor] = 1e6  # the floor's solref dominates the contact
        if c.slope_deg:
            a = np.deg2rad(c.slope_deg)
            m.opt.gravity[:] = 9.81 * np.array([-np.sin(a), 0.0, -np.cos(a)])  # uphill along +x
        if c.missing_leg:
            for g in ("rm_a", "rm_b"):
                gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g)
                m.geom_contype[gid] = m.geom_conaffinity[gid] = 0
                m.geom_rgba[gid, 3] = 0.1
        self._joints = [m.joint(n).qposadr[0] for n in ("lf", "rf")]
        self._dofs = [m.joint(n).dofadr[0] for n in ("lf", "rf")]
        self.data = mujoco.MjData(m)
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self, x: float = 0.0, y: float = 0.0, yaw: float = 0.0):
        mujoco.mj_resetData(self.model, self.data)
        q = self.data.qpos
        q[0:3] = (x, y, 0.03)
        q[3:7] = (np.cos(yaw / 2), 0, 0, np.sin(yaw / 2))
        if self.cond.payload_kg:
            pid = self.model.jnt_qposadr[self.model.body("payload").jntadr[0]]  # its freejoint, behind the robot
            q[pid : pid + 3] = (x - 0.08 * np.cos(yaw), y - 0.08 * np.sin(yaw), 0.012)
            q[pid + 3 : pid + 7] = (np.cos(yaw / 2), 0, 0, np.sin(yaw / 2))
        mujoco.mj_forward(self.model, self.data)
        self.setpoint = np.zeros(2)
        self.integral = np.zeros(2)
        self.run_time = 0.0
        self.current = np.zeros(2)
        # Settle onto the legs.
        self.advance(0.3)
        self.run_time = 0.0

    def set_setpoint(self, v) -> np.ndarray:
        """Apply a velocity setpoint (rad/s, per side), clipped to SETPOINT_LIMITS; returns it."""
        self.setpoint = np.clip(np.asarray(v, np.float64), *SETPOINT_LIMITS)
        if not np.any(self.setpoint):
            self.integral[:] = 0.0
        return self.setpoint

    def battery(self) -> float:
        return 4.0 - 0.1 * self.run_time / 600.0 - 0.5 * float(np.sum(np.abs(self.current)))

    def advance(self, seconds: float):
        d = self.data
        for _ in range(int(round(seconds / DT))):
            w = d.qvel[self._dofs]
            err = self.setpoint - w
            self.integral = np.clip(self.integral + err * DT, -2.0, 2.0)
            vbat = max(self.battery(), 0.0)
            volts = np.clip(self.KP * err + self.KI * self.integral, -vbat, vbat)
            volts = np.where(self.setpoint == 0, 0.0, volts)  # stopped: motors off
            self.current = (volts - self.K_E * w) / self.R
            d.ctrl[:] = self.K_T * self.current
            mujoco.mj_step(self.model, d)
            self.run_time += DT

    def _rpy(self) -> np.ndarray:
        """Roll, pitch, yaw of the body from its freejoint quaternion."""
        w, x, y, z = self.data.qpos[3:7]
        return np.array([np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
                         np.arcsin(np.clip(2 * (w * y - z * x), -1, 1)),
                         np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))])

    def true_pose(self) -> np.ndarray:
        """(x, y, yaw) of the body, without any estimation bias."""
        return np.array([self.data.qpos[0], self.data.qpos[1], self._rpy()[2]])

    def state(self) -> np.ndarray:
        """The 24 floats of protocol.STATE_FIELDS, as the robot and motion capture would report them."""
        d, rng, c = self.data, self.rng, self.cond
        roll, pitch, yaw = self._rpy()
        yaw = yaw + c.pose_bias[2]
        pos = d.qpos[0:3] + np.array([c.pose_bias[0], c.pose_bias[1], 0.0]) + rng.normal(0, 5e-4, 3)
        vel = d.qvel[0:3] + rng.normal(0, 5e-3, 3)
        # freejoint angular velocity is in the body frame
        ang = d.qvel[3:6] + rng.normal(0, 1e-2, 3)
        legs = d.qpos[self._joints]
        legv = d.qvel[self._dofs]
        bemf = self.K_E * legv + rng.normal(0, 5e-3, 2)
        out = np.concatenate([
            pos, vel,
            [np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)],
            ang, bemf,
            [np.cos(legs[0]), np.sin(legs[0]), np.cos(legs[1]), np.sin(legs[1])],
            legv + rng.normal(0, 0.05, 2), [self.battery() + rng.normal(0, 2e-3)],
        ])
        return out.astype(np.float32)


def serve(sim: MillirobotSim, url: str, state_hz: float = 50.0, speed: float = 1.0, duration: float | None = None,
          log=print, stop=None):
    """Run `sim` as a robot on `url` (listening): stream STATE, obey SETPOINT/STOP, watchdog stop.

    Runs for `duration` seconds (None: until interrupted) or until `stop` (a threading.Event) is set.
    """
    link = open_transport(url, listen=True)
    incoming = P.Filter(P.SETPOINT, max_age=1.0)
    seq, period, hello_sent = P.session_start() - 1, 1.0 / state_hz, False
    last_cmd = -np.inf
    start = next_t = time.monotonic()
    log(f"millirobot sim ({sim.name}) listening on {link.address[0]}:{link.address[1]}, speed x{speed}")
    try:
        while (duration is None or time.monotonic() - start < duration) and not (stop and stop.is_set()):
            for frame, t in link.recv():
                try:
                    msg = P.decode(frame)
                except P.ProtocolError as e:
                    incoming.reject(e.reason)
                    continue
                if msg.kind == P.STOP:  # obeyed even when late or out of order: stopping is always safe
                    sim.set_setpoint((0.0, 0.0))
                    last_cmd = t
                    continue
                msg, _ = incoming.check(msg, t)
                if msg is not None:
                    sim.set_setpoint(msg.payload)
                    last_cmd = t
            if time.monotonic() - last_cmd > WATCHDOG_S:
                sim.set_setpoint((0.0, 0.0))
            sim.advance(period * speed)
            if not hello_sent and link.peer is not None:  # our counter starts here: say so once we know to whom
                seq += 1
                hello_sent = link.send(P.encode(P.HELLO, seq, time.monotonic()))
            seq += 1
            link.send(P.encode(P.STATE, seq, time.monotonic(), sim.state()))
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
    finally:
        link.close()
