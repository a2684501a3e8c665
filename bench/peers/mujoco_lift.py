#!/usr/bin/env python3
"""MuJoCo stepping liftrl's lift scene: the peer of `liftrl bench sim --policy random`.

The scene is built from the same files and numbers as ours, not from MuJoCo Menagerie's Panda:
the kinematic tree, masses, inertias, joint limits and collision primitives come from
`assets/franka_panda.urdf` (translated to MJCF here, so the capsules stay capsules), and the
physics settings are liftrl's defaults (`shared/src/env_config.rs`): dt 0.01 s, 2 physics
steps per control step, arm PD 80 N·m/rad / 4 N·m·s/rad, fingers 2000 N/m / 100 N·s/m,
armature 0.1, gravity compensation of the robot, effort limits from the URDF, a 4 cm 0.1 kg
cube on a table whose top is at z = 0; only the hand and the fingers touch the cube and the
table, as in liftrl (`scene.colliding_links`).

Actions are ours: uniform in [-1, 1] on 8 dims, a fresh draw every control step, arm target =
default + 0.5·a, fingers open/closed by the sign of a[7]. Episodes are 250 control steps from
the default pose with the cube at a random spawn, then the next episode starts.

What is timed: `mujoco.rollout` (MuJoCo's C++ multi-episode stepper; no Python per step) over
`--envs` episodes at once on `--threads` threads, writing the full physics state of every step
into a preallocated array. By default each env runs its whole episode in one go (rollout's own
order: an env stays in the core's caches for 500 physics steps); with `--chunk K` every env
advances K control steps per call, the order of a batched RL env that gets K actions per env
from each policy pass (`liftrl bench sim --chunk K`; `liftrl train`'s workers play chunks of
k = 4), and `--lockstep` is `--chunk 1`, one control step per call. Between calls the states are
carried — but not the solver's warm start, which rollout neither reads from the full-physics
state nor returns — and each call is one Python call for all envs. An episode's last chunk is
what is left of its 250 control steps (2 for K = 4), as in liftrl. What is not timed: building
the model, drawing the random controls.
MuJoCo does not compute our observations, rewards or resets inside the timed loop, so this
favours the peer slightly.

Usage: python bench/peers/mujoco_lift.py --envs 64 --threads 1 --seconds 10 [--chunk K | --lockstep] [--json]
Needs the `mujoco` package (bench/peers/setup.sh installs it into bench/peers/.venv).
"""

import argparse
import json
import math
import os
import time
import xml.etree.ElementTree as ET

HERE = os.path.dirname(os.path.abspath(__file__))
URDF = os.path.join(HERE, "..", "..", "assets", "franka_panda.urdf")

# liftrl's defaults (shared/src/env_config.rs).
PHYSICS_DT = 0.01
DECIMATION = 2
EPISODE_STEPS = 250
DEFAULT_Q = [0.0, -0.569, 0.0, -2.810, 0.0, 3.037, 0.741]
FINGER_OPEN, FINGER_CLOSED = 0.04, 0.0
ACTION_SCALE = 0.5
ARM_KP, ARM_KV, FINGER_KP, FINGER_KV = 80.0, 4.0, 2000.0, 100.0
ARM_ARMATURE, FINGER_ARMATURE = 0.1, 0.1
CUBE_SIZE, CUBE_MASS = 0.04, 0.1
CUBE_FRICTION, PAD_FRICTION, TABLE_FRICTION = 1.0, 1.0, 0.5
TABLE_CENTER, TABLE_HALF = (0.45, 0.0), (0.5, 0.6)
CUBE_SPAWN = (0.5, 0.0, 0.055)
CUBE_OFFSET_X, CUBE_OFFSET_Y = (-0.1, 0.1), (-0.25, 0.25)
COLLIDING_LINKS = {"panda_hand", "panda_leftfinger", "panda_rightfinger"}


def _vec(s, n=3):
    v = [float(x) for x in (s or "").split()]
    return v if len(v) == n else [0.0] * n


def _quat_from_rpy(r, p, y):
    """URDF's fixed-axis roll-pitch-yaw as a MuJoCo quaternion (w x y z)."""
    cr, sr, cp, sp, cy, sy = math.cos(r / 2), math.sin(r / 2), math.cos(p / 2), math.sin(p / 2), math.cos(y / 2), math.sin(y / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def _pose_attrs(origin):
    if origin is None:
        return ""
    xyz = _vec(origin.get("xyz"))
    q = _quat_from_rpy(*_vec(origin.get("rpy")))
    return 'pos="%g %g %g" quat="%.17g %.17g %.17g %.17g"' % (*xyz, *q)


def mjcf_from_urdf(path=URDF):
    """Our URDF as an MJCF body tree, plus the scene around it."""
    robot = ET.parse(path).getroot()
    links = {l.get("name"): l for l in robot.findall("link")}
    joints = robot.findall("joint")
    children = {}
    for j in joints:
        children.setdefault(j.find("parent").get("link"), []).append(j)
    arm_joints, finger_joints = [], []

    def link_xml(name, depth):
        link = links[name]
        out = []
        pad = "  " * depth
        inertial = link.find("inertial")
        if inertial is not None:
            i = inertial.find("inertia")
            diag = [float(i.get(k)) for k in ("ixx", "iyy", "izz")]
            out.append('%s<inertial %s mass="%s" diaginertia="%g %g %g"/>' % (pad, _pose_attrs(inertial.find("origin")), inertial.find("mass").get("value"), *diag))
        collides = name in COLLIDING_LINKS
        # contype 2 / conaffinity 0: a robot geom touches the cube and the table (their
        # conaffinity has bit 2), never another robot geom, as in liftrl.
        friction = PAD_FRICTION if "finger" in name else TABLE_FRICTION
        for c in link.findall("collision"):
            g = c.find("geometry")[0]
            attrs = _pose_attrs(c.find("origin"))
            if g.tag == "capsule":
                size = "%s %g" % (g.get("radius"), float(g.get("length")) / 2)
            elif g.tag == "cylinder":
                size = "%s %g" % (g.get("radius"), float(g.get("length")) / 2)
            elif g.tag == "box":
                size = "%g %g %g" % tuple(x / 2 for x in _vec(g.get("size")))
            elif g.tag == "sphere":
                size = g.get("radius")
            else:
                raise SystemExit("%s: link %s: geometry <%s> has no primitive here" % (path, name, g.tag))
            con = 'contype="2" conaffinity="0"' if collides else 'contype="0" conaffinity="0"'
            out.append('%s<geom type="%s" size="%s" %s %s friction="%g 0.005 0.0001" mass="0"/>' % (pad, g.tag, size, attrs, con, friction))
        for j in children.get(name, []):
            child = j.find("child").get("link")
            out.append('%s<body name="%s" %s gravcomp="1">' % (pad, child, _pose_attrs(j.find("origin"))))
            jt = j.get("type")
            if jt in ("revolute", "prismatic"):
                lim = j.find("limit")
                axis = " ".join(j.find("axis").get("xyz").split())
                kind = "hinge" if jt == "revolute" else "slide"
                arm = jt == "revolute"
                (arm_joints if arm else finger_joints).append((j.get("name"), float(lim.get("effort"))))
                out.append(
                    '%s  <joint name="%s" type="%s" axis="%s" range="%s %s" limited="true" armature="%g"/>'
                    % (pad, j.get("name"), kind, axis, lim.get("lower"), lim.get("upper"), ARM_ARMATURE if arm else FINGER_ARMATURE)
                )
            out.extend(link_xml(child, depth + 1))
            out.append("%s</body>" % pad)
        return out

    root = next(n for n in links if all(j.find("child").get("link") != n for j in joints))
    body = "\n".join(link_xml(root, 3))
    act = []
    for name, effort in arm_joints:
        act.append('<position joint="%s" kp="%g" kv="%g" forcelimited="true" forcerange="-%g %g"/>' % (name, ARM_KP, ARM_KV, effort, effort))
    for name, effort in finger_joints:
        act.append('<position joint="%s" kp="%g" kv="%g" forcelimited="true" forcerange="-%g %g"/>' % (name, FINGER_KP, FINGER_KV, effort, effort))
    h = CUBE_SIZE / 2
    return (
        """<mujoco model="liftrl-lift-peer">
  <compiler angle="radian"/>
  <option timestep="%g" integrator="implicitfast" gravity="0 0 -9.81"/>
  <worldbody>
    <geom name="table" type="box" pos="%g %g -0.025" size="%g %g 0.025" contype="1" conaffinity="2" friction="%g 0.005 0.0001"/>
    <body name="cube" pos="%g %g %g">
      <freejoint/>
      <geom type="box" size="%g %g %g" mass="%g" contype="1" conaffinity="3" friction="%g 0.005 0.0001"/>
    </body>
    <body name="%s">
%s
    </body>
  </worldbody>
  <actuator>
    %s
  </actuator>
</mujoco>"""
        % (PHYSICS_DT, *TABLE_CENTER, *TABLE_HALF, TABLE_FRICTION, *CUBE_SPAWN, h, h, h, CUBE_MASS, CUBE_FRICTION, root, body, "\n    ".join(act)),
        len(arm_joints),
        len(finger_joints),
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", type=int, default=64, help="episodes stepped together (default 64)")
    ap.add_argument("--threads", type=int, default=1, help="threads of mujoco.rollout (default 1)")
    ap.add_argument("--seconds", type=float, default=10.0, help="wall-clock seconds to measure, at least (default 10)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--chunk",
        type=int,
        default=EPISODE_STEPS,
        help="control steps every env advances per call (1 = lockstep, a batched RL env's order; default %d, each env's whole episode in turn)" % EPISODE_STEPS,
    )
    ap.add_argument("--lockstep", action="store_true", help="the same as --chunk 1")
    ap.add_argument("--print-mjcf", action="store_true", help="print the generated MJCF and exit")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    a = ap.parse_args()
    xml, n_arm, n_finger = mjcf_from_urdf()
    if a.print_mjcf:
        print(xml)
        return
    try:
        import mujoco
        import numpy as np
        from mujoco import rollout
    except ImportError as e:
        raise SystemExit("mujoco_lift.py: %s; run bench/peers/setup.sh first (it installs mujoco into bench/peers/.venv)" % e)
    if a.lockstep:
        a.chunk = 1
    if a.envs < 1 or a.threads < 1 or not a.seconds > 0:
        raise SystemExit("mujoco_lift.py: --envs and --threads must be at least 1, --seconds positive")
    if not 1 <= a.chunk <= EPISODE_STEPS:
        raise SystemExit("mujoco_lift.py: --chunk must be 1..=%d control steps, got %d" % (EPISODE_STEPS, a.chunk))

    model = mujoco.MjModel.from_xml_string(xml)
    assert model.nu == n_arm + n_finger == 9, "expected 7 arm and 2 finger actuators, got %d" % model.nu
    rng = np.random.default_rng(a.seed)
    data = [mujoco.MjData(model) for _ in range(a.threads)]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nstate = mujoco.mj_stateSize(model, spec)
    init = np.empty((a.envs, nstate))
    d = data[0]
    cube_adr = model.jnt_qposadr[model.body_jntadr[model.body("cube").id]]
    for e in range(a.envs):
        mujoco.mj_resetData(model, d)
        arm_adr = [model.jnt_qposadr[model.actuator_trnid[i, 0]] for i in range(model.nu)]
        for i, q in enumerate(DEFAULT_Q):
            d.qpos[arm_adr[i]] = q
        for i in range(n_arm, model.nu):
            d.qpos[arm_adr[i]] = FINGER_OPEN
        d.qpos[cube_adr : cube_adr + 3] = (
            CUBE_SPAWN[0] + rng.uniform(*CUBE_OFFSET_X),
            CUBE_SPAWN[1] + rng.uniform(*CUBE_OFFSET_Y),
            CUBE_SPAWN[2],
        )
        mujoco.mj_forward(model, d)
        mujoco.mj_getState(model, d, init[e], spec)

    # One episode of random actions per env, each held for DECIMATION physics steps.
    actions = rng.uniform(-1.0, 1.0, size=(a.envs, EPISODE_STEPS, 8))
    ctrl = np.empty((a.envs, EPISODE_STEPS, model.nu))
    ctrl[:, :, :n_arm] = np.asarray(DEFAULT_Q) + ACTION_SCALE * actions[:, :, :7]
    ctrl[:, :, n_arm:] = np.where(actions[:, :, 7:8] >= 0.0, FINGER_OPEN, FINGER_CLOSED)
    ctrl = np.ascontiguousarray(np.repeat(ctrl, DECIMATION, axis=1))
    # Physics steps per rollout call: `--chunk` control steps (the episode's last call gets what
    # is left of it); one preallocated output per call length.
    lens = [min(a.chunk, EPISODE_STEPS - t) for t in range(0, EPISODE_STEPS, a.chunk)]
    outs = {n: (np.empty((a.envs, n * DECIMATION, nstate)), np.empty((a.envs, n * DECIMATION, model.nsensordata))) for n in set(lens)}
    state = outs[lens[-1]][0]

    if a.chunk == EPISODE_STEPS:

        def one_round():
            st, sd = outs[EPISODE_STEPS]
            rollout.rollout(model, data, init, ctrl, nstep=EPISODE_STEPS * DECIMATION, state=st, sensordata=sd, persistent_pool=a.threads > 1)

    else:
        # Every env `--chunk` control steps per call, as a batched RL env steps: the states
        # carried from call to call (the solver's warm start is not: rollout neither takes it in
        # the full-physics state nor returns it, so each call's first physics step starts cold).
        cur = np.empty_like(init)
        # Per call: its controls (contiguous, sliced before timing), physics steps and outputs.
        calls = [
            (np.ascontiguousarray(ctrl[:, t * DECIMATION : (t + n) * DECIMATION]), n * DECIMATION, outs[n])
            for t, n in zip(range(0, EPISODE_STEPS, a.chunk), lens)
        ]

        def one_round():
            cur[:] = init
            for c, n, (st, sd) in calls:
                rollout.rollout(model, data, cur, c, nstep=n, state=st, sensordata=sd, persistent_pool=a.threads > 1)
                cur[:] = st[:, -1]

    one_round()  # warm-up, not counted
    rounds, t0 = 0, time.perf_counter()
    while True:
        one_round()
        rounds += 1
        wall = time.perf_counter() - t0
        if wall >= a.seconds:
            break
    if not np.isfinite(state).all():
        raise SystemExit("mujoco_lift.py: the simulation produced non-finite states")
    env_steps = rounds * a.envs * EPISODE_STEPS
    rate = env_steps / wall
    out = {
        "peer": "mujoco",
        "mujoco_version": mujoco.__version__,
        "envs": a.envs,
        "threads": a.threads,
        "chunk": a.chunk,
        "lockstep": a.chunk == 1,
        "env_steps": env_steps,
        "wall_s": wall,
        "env_steps_per_s": rate,
        "us_per_env_step": a.threads / rate * 1e6,
        "loadavg_1min": os.getloadavg()[0],
    }
    if a.json:
        print(json.dumps(out))
    else:
        print("mujoco %s: %d envs, %d thread(s): %.0f env-steps/s (%.1f µs per env step per core)" % (mujoco.__version__, a.envs, a.threads, rate, out["us_per_env_step"]))


if __name__ == "__main__":
    main()
