"""Proliferation: one demo -> many episodes whose motion relative to each phase's object is the demo's."""

from dataclasses import replace

import numpy as np
import pytest

from egoshot import geometry as geo
from egoshot.data.proliferate import (STATE_DIM, ProliferationConfig, demo_phases, jaw_mean_rotation, make_episode,
                                      own_clouds, phase_references, poses_in_main, proliferate, recovery_episode)
from egoshot.errors import UserError

@pytest.fixture(scope="module")
def demo(pick_and_place_demo):
    return pick_and_place_demo


def test_phase_references_follow_the_events(demo):
    """Approach the cube, carry it relative to the box it is put on, retreat from the box."""
    assert phase_references(demo, own_clouds(demo), poses_in_main(demo)) == ["cube", "box", "box"]
    phases = demo_phases(demo)
    # The side each object showed the hand: the hand came in from the cube's -y (the camera, along +y,
    # filmed from across it); the robot's arm will come from its base, so that side is turned to it.
    assert np.allclose(phases.facing["cube"], [0.0, -1.0], atol=1e-6)
    assert np.allclose(phases.facing["box"], np.array([-0.25, -0.15]) / np.hypot(0.25, 0.15), atol=1e-6)
    assert np.allclose(np.ptp(phases.clouds["box"], axis=0), 0.20)  # own frame: centred on its origin
    assert abs(phases.clouds["box"][:, :2].mean(axis=0)).max() < 1e-9


def test_an_object_carried_and_put_back_where_it_stood_was_carried(demo):
    """A container lifted over the box, poured out and put back in its own place moved while held:
    its carry is relative to the box it went to, not to itself (in its own frame the held gripper
    stays still, and a policy learns to stay)."""
    n = demo.n_frames
    on_box = np.array([0.25, 0.0, 0.22])
    cube_world = np.stack([np.eye(4)] * n)
    for i in range(40, 80):  # out to the box and back, held
        cube_world[i] = geo.make_T(p=on_box * (1 - abs(i - 60) / 20))
    G_world = cube_world @ demo.T_obj_gripper[39]
    back = replace(demo, T_obj_gripper=np.linalg.inv(cube_world) @ G_world,
                   T_obj_other={"box": np.linalg.inv(cube_world) @ geo.make_T(p=[0.25, 0.0, 0.0])})
    assert phase_references(back, own_clouds(back), poses_in_main(back)) == ["cube", "box", "box"]


def test_a_hand_starting_over_the_object_leaves_the_camera_to_tell_its_facing(demo):
    """A hand that starts right above the cube shows no side of it: the person's camera does (+y)."""
    G = demo.T_obj_gripper.copy()
    G[0, :3, 3] = [0.0, -0.02, 0.25]
    phases = demo_phases(replace(demo, T_obj_gripper=G))
    assert np.allclose(phases.facing["cube"], [0.0, 1.0], atol=1e-6)


def test_episode_is_the_demo_in_each_reference_frame(demo):
    """The first object placed afresh, the others where the demo had them: after the approach, every step
    in its phase's reference frame is the demo's pose there, scaled; the state carries it, and the
    actions integrate to the next pose."""
    config = ProliferationConfig(around=0.0, spread=(1.0, 1.0), turn=0.0, dwell=0, max_speed=np.inf,
                                 max_angular_speed=np.inf, speedup=1, join=np.inf, robot_grasps=False)
    phases = demo_phases(demo, config.dt, config.dwell)
    rng = np.random.default_rng(0)
    episodes = [e for e in (make_episode(phases, config, rng) for _ in range(10)) if e is not None]
    assert len(episodes) >= 5
    for ep in episodes:
        demo_part = slice(ep.demo_start, None)
        for j, k in zip(range(ep.demo_start, len(ep.state)), phases.phase):
            T = np.linalg.inv(ep.T_world_obj[phases.references[k]]) @ ep.T_world_ee[j]
            expected = phases.T_ref_gripper[j - ep.demo_start].copy()
            expected[:3, 3] *= ep.scale
            assert np.allclose(T, expected, atol=1e-9)
        assert ep.state.shape[1] == STATE_DIM and np.isfinite(ep.state[demo_part]).all()
        for j in range(len(ep.state) - 1):  # integrating an action gives the next pose, in that step's frame
            ref = phases.references[ep.phase[j]]
            T_inv = np.linalg.inv(ep.T_world_obj[ref])
            nxt = geo.integrate_twist(T_inv @ ep.T_world_ee[j], ep.action[j, :3], ep.action[j, 3:6], config.dt)
            assert np.allclose(nxt, T_inv @ ep.T_world_ee[j + 1], atol=1e-6)
        # The cube stands in front of the robot, its person-side toward the robot's base.
        T_cube = ep.T_world_obj["cube"]
        to_base = -T_cube[:2, 3] / np.linalg.norm(T_cube[:2, 3])
        assert T_cube[:2, :2] @ phases.facing["cube"] @ to_base > np.cos(config.facing + config.bearing) - 1e-6


def test_nudged_objects_keep_the_demo_in_the_second_half_of_each_phase(demo):
    """With the box swung around the cube, moved and turned, each phase's second half
    is still exactly the demo's motion relative to its reference (the first half bends from where the
    previous phase ended)."""
    config = ProliferationConfig(dwell=0, scale=(1.0, 1.0), max_speed=np.inf, max_angular_speed=np.inf, speedup=1,
                                 join=np.inf, robot_grasps=False)
    phases = demo_phases(demo, config.dt, config.dwell)
    rng = np.random.default_rng(1)
    ep = next(e for e in (make_episode(phases, config, rng) for _ in range(20)) if e is not None)
    for k, ref in enumerate(phases.references):
        idx = np.flatnonzero(phases.phase == k)
        for i in idx[len(idx) // 2 + 1:]:
            T = np.linalg.inv(ep.T_world_obj[ref]) @ ep.T_world_ee[ep.demo_start + i]
            assert np.allclose(T, phases.T_ref_gripper[i], atol=1e-9)


def test_episodes_keep_to_the_robots_pace_along_the_demos_path(demo):
    """Fast demo moves are split into steps the arm can follow; the path still passes every demo pose."""
    config = ProliferationConfig(dwell=0, scale=(1.0, 1.0), max_speed=0.1, max_angular_speed=0.5, approach_speed=0.05,
                                 speedup=1)
    fast = replace(config, max_speed=np.inf, max_angular_speed=np.inf)
    phases = demo_phases(demo, config.dt, config.dwell)
    seed = next(i for i in range(50) if make_episode(phases, config, np.random.default_rng(i)) is not None)
    slow_ep = make_episode(phases, config, np.random.default_rng(seed))
    fast_ep = make_episode(phases, fast, np.random.default_rng(seed))  # the same draw, not retimed
    assert np.linalg.norm(slow_ep.action[:, :3], axis=1).max() <= config.max_speed + 1e-6
    assert np.linalg.norm(slow_ep.action[:, 3:6], axis=1).max() <= config.max_angular_speed + 1e-6
    assert np.linalg.norm(fast_ep.action[:, :3], axis=1).max() > config.max_speed  # the demo was faster
    assert len(slow_ep.state) > len(fast_ep.state)
    slow = slow_ep.T_world_ee[:, :3, 3]
    for p in fast_ep.T_world_ee[fast_ep.demo_start:, :3, 3]:  # (the approach to it takes as long as its turn)
        assert np.linalg.norm(slow - p, axis=1).min() < 1e-9
    assert list(np.unique(slow_ep.phase)) == list(np.unique(fast_ep.phase))


def test_where_the_person_was_slower_than_the_robot_it_goes_at_its_pace(demo):
    """The demo filmed at an eighth of its speed (32 s) is slower than the robot's pace: run up to
    ``speedup`` times faster (the first phase: the robot joins it near its end), never faster than the
    pace, through the demo's own poses, to the same end, with its events and dwell."""
    config = ProliferationConfig(dwell=1, scale=(1.0, 1.0), max_speed=0.1, max_angular_speed=0.5, speedup=2)
    phases = demo_phases(replace(demo, fps=demo.fps / 8), config.dt, config.dwell)
    seed = next(i for i in range(50) if make_episode(phases, config, np.random.default_rng(i)) is not None)
    brisk = make_episode(phases, config, np.random.default_rng(seed))
    slow = make_episode(phases, replace(config, speedup=1), np.random.default_rng(seed))  # the same draw
    steps = [((brisk.phase == k).sum(), (slow.phase == k).sum()) for k in range(1, phases.n_events + 1)]
    assert all(b < s for b, s in steps)  # (the carry's first half is bent onto the robot's grasp, at its pace)
    assert steps[-1][0] <= steps[-1][1] // 2 + 1  # the retreat, as the person made it, twice as fast
    assert np.linalg.norm(brisk.action[:, :3], axis=1).max() <= config.max_speed + 1e-6
    assert np.allclose(brisk.T_world_ee[-1], slow.T_world_ee[-1])
    last, ref = phases.n_events, phases.references[-1]
    demo_poses = phases.T_ref_gripper[phases.phase == last][:, :3, 3]
    for T in brisk.T_world_ee[brisk.phase == last]:  # (the last phase's reference, the box, stays put)
        assert np.linalg.norm(demo_poses - (np.linalg.inv(brisk.T_world_obj[ref]) @ T)[:3, 3], axis=1).min() < 1e-9
    g = brisk.action[:, 6]
    switches = np.flatnonzero(np.diff(g) != 0) + 1
    assert list(g[switches]) == [1.0, 0.0] and np.allclose(brisk.action[switches, :6], 0.0)


def test_the_robot_joins_the_first_phase_near_its_end(demo):
    """The person's hand came from afar; the robot comes from its start pose and joins the demo's first
    phase only where it is within ``join`` of that phase's end."""
    config = ProliferationConfig(dwell=0, join=0.05)
    phases = demo_phases(demo, config.dt, config.dwell)
    ep = next(e for e in (make_episode(phases, config, np.random.default_rng(i)) for i in range(30)) if e is not None)
    T = np.linalg.inv(ep.T_world_obj[phases.references[0]]) @ ep.T_world_ee[ep.demo_start]
    end = phases.in_frame(phases.references[0], [np.flatnonzero(phases.phase == 0)[-1]])[0]
    assert np.linalg.norm(T[:3, 3] - ep.scale * end[:3, 3]) <= ep.scale * config.join + 1e-9
    assert list(np.unique(ep.phase)) == list(range(phases.n_events + 1))


def test_a_rolled_hand_grasp_becomes_a_level_robot_grasp(demo):
    """A hand that pinched the cube rolled 30 deg: the episode closes with level jaws (as the executor
    does), at the demo's place, and the carry starts from there."""
    from egoshot.data.proliferate import robot_grasp

    config = ProliferationConfig(dwell=1)
    phases = demo_phases(demo, config.dt, config.dwell)
    roll = geo.make_T(geo.axis_angle_to_matrix([np.radians(30), 0.0, 0.0]))  # tilts the closing axis (y)
    phases.T_obj_gripper = phases.T_obj_gripper @ roll
    key = phases.keyposes()[0]
    assert abs(key[2, 1]) > 0.3  # the hand's jaws are not level
    ep = next(e for e in (make_episode(phases, config, np.random.default_rng(i)) for i in range(30)) if e is not None)
    j = int(np.argmax(np.diff(ep.action[:, 6]) != 0)) + 1  # the event's step
    T = np.linalg.inv(ep.T_world_obj["cube"]) @ ep.T_world_ee[j]
    assert abs(T[2, 1]) < 1e-6  # level
    expected = robot_grasp(key, phases.clouds["cube"])
    assert np.allclose(T[:3, 3], ep.scale * expected[:3, 3], atol=0.01)


def test_gripper_commands_and_dwell(demo):
    """The event's step issues the new command from the old phase; dwell adds still steps after it."""
    ep = proliferate(demo, ProliferationConfig(episodes=1, dwell=1))[0]
    g = ep.action[:, 6]
    switches = np.flatnonzero(np.diff(g) != 0) + 1
    assert list(g[switches]) == [1.0, 0.0]  # close, then open
    for j in switches:
        assert ep.state[j, 9] != g[j]  # the state still holds the old command
        assert ep.phase[j] == ep.phase[j - 1] and ep.phase[j + 1] == ep.phase[j] + 1
        assert np.allclose(ep.action[j, :6], 0.0)  # the dwell: still while the gripper acts


def test_out_of_reach_episodes_are_dropped(demo):
    """A reach box that excludes the demo's heights leaves no valid episode: a clear error."""
    config = ProliferationConfig(episodes=3, reach=((0.15, -0.45, 0.0), (0.85, 0.45, 0.1)))
    with pytest.raises(UserError, match="reach"):
        proliferate(demo, config)
    ok = proliferate(demo, replace(config, reach=ProliferationConfig().reach, recoveries=0))
    assert len(ok) == 3 and all(e.T_world_ee[:, 2, 3].min() >= 0.0 for e in ok)


def test_the_robot_grasp_never_bends_the_carry_into_the_table(demo):
    """The demo's pinch reads 6 cm high at the close, its next sample 1 cm over the true close (lifting
    noise): lowering the close to the robot's grasp takes the carry after it no deeper than that."""
    config = ProliferationConfig(dwell=1)
    phases = demo_phases(demo, config.dt, config.dwell)
    close, dwell, after = np.flatnonzero(phases.phase == 1)[:3]
    phases.T_obj_other["box"][after] = phases.T_obj_other["box"][close]  # the carry's first sample: the
    phases.T_obj_gripper[after] = phases.T_obj_gripper[close]             # close's pose, 1 cm higher
    phases.T_obj_gripper[after, 2, 3] += 0.01
    phases.T_obj_gripper[[close, dwell], 2, 3] += 0.06  # the pinch read 6 cm high
    episodes = [e for e in (make_episode(phases, config, np.random.default_rng(i)) for i in range(30)) if e is not None]
    assert episodes, "every episode went through the table"
    for ep in episodes:
        closed = np.flatnonzero(ep.action[:, 6] > 0.5)  # from the close's step on, while carrying
        assert np.all(ep.T_world_ee[closed, 2, 3] >= ep.T_world_ee[closed[0], 2, 3] - 1e-9)


def test_the_robot_grasp_straddles_the_objects_middle_along_the_jaws():
    """A pinch seen 1 cm off a grape's middle along the closing axis would put one finger on its top,
    and one 5 mm off along the fingers' width pinches it at the pads' edge: the robot's jaws close
    across the middle, the pads wholly on it.  A long tube held near its end keeps the hand's place
    along it, as far as the pads stay on the tube.  A wheel lying flat touches the jaws across its
    middle only: the pads are centred there, not left with the wheel at their edge."""
    from egoshot.data.proliferate import FINGER_HALF_WIDTH, robot_grasp

    rng = np.random.default_rng(0)
    d = rng.normal(size=(400, 3))
    grape = 0.012 * d / np.linalg.norm(d, axis=1, keepdims=True) + [0.0, 0.0, 0.012]
    down = np.diag([1.0, -1.0, -1.0])  # approach from above, jaws closing along world y, pads' width along x
    grasp = robot_grasp(geo.make_T(down, [0.005, 0.01, 0.02]), grape)
    assert abs(grasp[1, 3]) < 0.001 and abs(grasp[0, 3]) <= 0.012 - FINGER_HALF_WIDTH + 1e-3
    t = rng.uniform(0, np.pi, 400)
    tube = np.column_stack([rng.uniform(-0.07, 0.07, 400), 0.01 * np.cos(t), 0.01 + 0.01 * np.sin(t)])  # along x
    grasp = robot_grasp(geo.make_T(down, [0.05, 0.008, 0.02]), tube)
    assert abs(grasp[1, 3]) < 0.001 and np.isclose(grasp[0, 3], 0.05)
    grasp = robot_grasp(geo.make_T(down, [0.066, 0.0, 0.02]), tube)  # 4 mm from its end
    assert -0.003 < tube[:, 0].max() - FINGER_HALF_WIDTH - grasp[0, 3] < 0.003  # the pads' edge at its end
    r, a = np.sqrt(rng.uniform(0, 0.03 ** 2, 300)), rng.uniform(-np.pi, np.pi, 300)  # its top face, seen
    wheel = np.column_stack([r * np.cos(a), r * np.sin(a), np.full(300, 0.025)]) + rng.normal(0, 0.001, (300, 3))
    grasp = robot_grasp(geo.make_T(down, [-0.011, 0.003, 0.02]), wheel)
    assert abs(grasp[0, 3]) < 0.003 and abs(grasp[1, 3]) < 0.002


def test_the_robot_grasp_reaches_down_to_what_it_pinches_not_to_the_tallest_part():
    """An L-shaped bracket: a 6.4 x 3.2 cm plate 1.2 cm thick, a 4.4 cm flange across its +x end.  Pinched
    from above 7 mm under half its height, the tips would close over the plate on air (across its width)
    or on the flange with one pad alone (along its length): they go down until the pads meet it centred,
    TIP_BELOW under the plate's top, also with the gripper tilted 20 deg as the demo's hand was.  A
    wheel's pinch, and a knob's on a wider base, stay where they were: the pads meet them centred."""
    from egoshot.data.proliferate import TIP_BELOW, robot_grasp

    rng = np.random.default_rng(0)
    plate = rng.uniform([-0.032, -0.016, 0.0], [0.02, 0.016, 0.012], (1500, 3))
    flange = rng.uniform([0.02, -0.016, 0.0], [0.032, 0.016, 0.044], (600, 3))
    bracket = np.concatenate([plate, flange])
    down = np.diag([1.0, -1.0, -1.0])  # closing along y
    tilted = geo.axis_angle_to_matrix([np.radians(20), 0.0, 0.0]) @ down
    lengthwise = geo.axis_angle_to_matrix([0.0, 0.0, np.pi / 2])
    for R in (down, tilted, lengthwise @ down, lengthwise @ tilted):
        grasp = robot_grasp(geo.make_T(R, [-0.004, 0.002, 0.03]), bracket)
        assert 0.012 - TIP_BELOW - 0.002 <= grasp[2, 3] <= 0.012 - TIP_BELOW + 1e-9
    r, a = 0.02 * np.sqrt(rng.uniform(0, 1, 600)), rng.uniform(-np.pi, np.pi, 600)  # its top face and rim
    wheel = np.column_stack([r * np.cos(a), r * np.sin(a), np.full(600, 0.024)])
    wheel[::3] = np.column_stack([0.02 * np.cos(a[::3]), 0.02 * np.sin(a[::3]), rng.uniform(0, 0.024, 200)])
    grasp = robot_grasp(geo.make_T(down, [0.0, 0.0, 0.03]), wheel)
    assert np.isclose(grasp[2, 3], 0.5 * wheel[:, 2].max() - TIP_BELOW)
    dial = np.concatenate([wheel * [1.5, 1.5, 0.6], wheel * [0.6, 0.6, 1.0] + [0.0, 0.0, 0.014]])  # 6 cm base, knob
    grasp = robot_grasp(geo.make_T(down, [0.0, 0.0, 0.05]), dial)
    assert np.isclose(grasp[2, 3], 0.5 * dial[:, 2].max() - TIP_BELOW)


def test_the_robot_grasp_holds_a_handle_by_the_handle():
    """A shaker (a 2.2 cm round wall, 12 cm tall) with a flat 8 mm tab standing out 3 cm on its -x side,
    pinched from above on the tab, seen 9 mm to its side and tilted 15 deg: the jaws close level across
    the tab, the pads wholly on it, where the hand held it -- not across the round wall, which turns in
    the pads.  A wider, shorter jar with the same pinch (its tab 3 cm farther out, under the pinch's
    height): the pose slides out onto its tab and down, fingertips 3 cm under the tab's top."""
    from egoshot.data.proliferate import FINGER_HALF_WIDTH, HANDLE_DEPTH, robot_grasp

    def container(radius, height, n=900):
        rng = np.random.default_rng(0)
        a, z = rng.uniform(-np.pi, np.pi, n), rng.uniform(0, height, n)
        tab = rng.uniform([-radius - 0.03, -0.004, 0.3 * height], [-radius, 0.004, height + 0.01], (n // 3, 3))
        return np.concatenate([np.column_stack([radius * np.cos(a), radius * np.sin(a), z]), tab])

    down = np.diag([1.0, -1.0, -1.0]) @ geo.axis_angle_to_matrix([0.0, np.radians(15), 0.0])  # tilted about y
    key = geo.make_T(down, [-0.037, 0.009, 0.092])
    grasp = robot_grasp(key, container(0.022, 0.12))
    assert -0.052 + FINGER_HALF_WIDTH - 0.003 <= grasp[0, 3] <= -0.022 - FINGER_HALF_WIDTH + 0.003  # on the tab
    assert abs(grasp[1, 3]) < 0.002 and abs(grasp[2, 1]) < 1e-9  # centred across it, level
    assert np.isclose(grasp[2, 3], 0.092)
    grasp = robot_grasp(key, container(0.03, 0.08))
    assert -0.06 + FINGER_HALF_WIDTH - 0.003 <= grasp[0, 3] <= -0.03 - FINGER_HALF_WIDTH + 0.003
    assert abs(grasp[1, 3]) < 0.002 and np.isclose(grasp[2, 3], 0.09 - HANDLE_DEPTH, atol=0.002)


def test_the_robot_grasp_squares_its_jaws_to_a_handle_seen_at_an_angle():
    """A jar's flat tab (8 mm thick, 3 cm long) seen as cameras see it: its two faces, one to the root and
    the other only near the tip.  A pinch from above whose jaws are 20 deg off the tab would square the
    tab to the pads as they close, and the jar would turn in the hand by that much: the jaws are turned
    to close flat on it (the long axis of those points would miss by 6 deg), still across its middle."""
    from egoshot.data.proliferate import robot_grasp

    rng = np.random.default_rng(0)
    a, z = rng.uniform(-np.pi, np.pi, 600), rng.uniform(0, 0.08, 600)
    wall = np.column_stack([0.03 * np.cos(a), 0.03 * np.sin(a), z])
    near_face = np.column_stack([rng.uniform(-0.06, -0.03, 150), np.full(150, -0.004), rng.uniform(0.025, 0.09, 150)])
    far_face = np.column_stack([rng.uniform(-0.06, -0.045, 60), np.full(60, 0.004), rng.uniform(0.025, 0.09, 60)])
    jar = np.concatenate([wall, near_face, far_face]) + rng.normal(0, 0.0005, (810, 3))
    for off in (-20.0, 20.0):
        down = geo.axis_angle_to_matrix([0.0, 0.0, np.radians(off)]) @ np.diag([1.0, -1.0, -1.0])
        grasp = robot_grasp(geo.make_T(down, [-0.045, 0.002, 0.07]), jar)
        assert np.degrees(np.arccos(abs(grasp[1, 1]))) < 2.0, f"jaws {off} deg off the tab"  # closing along y
        assert abs(grasp[1, 3]) < 0.002 and -0.06 < grasp[0, 3] < -0.03  # across the tab's middle, on it


def test_the_robot_grasp_turns_jaws_that_could_not_close_across_a_long_object():
    """A game controller (8 x 4.4 x 2.4 cm, two grips out of one long side) pinched from above as a round
    part was, its closing axis 14 deg off the controller's length and the pinch on a grip: 10 cm lie
    across the jaws, which open 8.  The jaws are turned about the vertical to close across its width, and
    centred on it.  A pinch that fits keeps its turn, and so does every pinch of a round part."""
    from egoshot.data.proliferate import JAW_OPENING, robot_grasp

    rng = np.random.default_rng(0)
    box = rng.uniform([-0.04, -0.022, 0.0], [0.04, 0.022, 0.024], (3000, 3))
    t = rng.uniform(0, 1, 400)
    ends = np.where(rng.uniform(size=400) < 0.5, 1.0, -1.0)
    axis = np.column_stack([ends * (0.035 + 0.007 * t), -0.005 - 0.023 * t, np.full(400, 0.012)])
    grips = axis + rng.normal(0, 0.006, (400, 3))
    controller = np.concatenate([box, grips])
    down = np.diag([1.0, -1.0, -1.0])  # from above, closing along y
    along = geo.axis_angle_to_matrix([0.0, 0.0, np.radians(90 - 14)]) @ down  # closing 14 deg off x
    grasp = robot_grasp(geo.make_T(along, [-0.034, -0.017, 0.02]), controller)
    assert np.degrees(np.arccos(abs(grasp[1, 1]))) < 45, "the jaws still close along the controller"
    local = (controller - grasp[:3, 3]) @ grasp[:3, :3]
    between = local[np.abs(local[:, 0]) < 0.01, 1]
    assert np.ptp(between) < JAW_OPENING - 0.01 and abs(between.min() + between.max()) < 0.01
    across = geo.axis_angle_to_matrix([0.0, 0.0, np.radians(20)]) @ down  # closing 20 deg off its width
    assert np.allclose(robot_grasp(geo.make_T(across, [0.0, 0.0, 0.02]), controller)[:3, :3], across)
    a = rng.uniform(-np.pi, np.pi, 800)
    part = np.column_stack([0.02 * np.cos(a), 0.02 * np.sin(a), rng.uniform(0, 0.05, 800)])
    for turn in (0.0, 40.0, 80.0):
        R = geo.axis_angle_to_matrix([0.0, 0.0, np.radians(turn)]) @ down
        assert np.allclose(robot_grasp(geo.make_T(R, [0.005, 0.0, 0.04]), part)[:3, :3], R)


def test_a_close_on_a_fixed_object_slides_onto_the_fin_it_pinches():
    """A case: a 20 cm lid and, at its front edge, a fin 4 cm long and 1.6 cm thick.  A pinch seen 1.5 cm
    behind the fin's middle and 1.2 cm to its side puts the pads on the lid behind it, and would close
    one finger on the fin: the pose slides along the pads' width onto the middle of the fin, and along
    the closing axis the jaws centre on it.  Over the lid's middle (nothing thinner than the jaws within
    reach) and on a portable object the pose is the hand's."""
    from egoshot.data.proliferate import FINGER_HALF_WIDTH, fixed_grasp

    rng = np.random.default_rng(0)
    lid = np.column_stack([rng.uniform(-0.1, 0.1, (2000, 2)), np.full(2000, 0.09)])
    fin = rng.uniform([-0.14, -0.008, 0.08], [-0.1, 0.008, 0.104], (150, 3))
    case = np.concatenate([lid, fin])
    down = np.diag([1.0, -1.0, -1.0])  # from above, the jaws closing across the fin (world y), pads along x
    key = geo.make_T(down, [-0.105, 0.012, 0.088])
    grasp = fixed_grasp(key, case)
    assert -0.14 + FINGER_HALF_WIDTH - 1e-9 <= grasp[0, 3] <= -0.1 - FINGER_HALF_WIDTH + 1e-9  # the pads on the fin
    assert abs(grasp[0, 3] + 0.12) < 0.004  # its middle
    assert abs(grasp[1, 3]) < 0.002  # the jaws either side of it
    assert grasp[2, 3] == key[2, 3] and np.allclose(grasp[:3, :3], down)
    over_lid = geo.make_T(down, [0.0, 0.0, 0.088])
    assert np.array_equal(fixed_grasp(over_lid, case), over_lid)
    assert np.array_equal(fixed_grasp(key, fin), key)  # 4 cm across: portable, robot_grasp's


def test_recovery_episodes_return_to_the_path_from_off_it(demo):
    """A recovery episode starts off its episode's path, in one phase, and its actions lead back onto it
    within ``recovery_steps``; from there it is the episode, step for step."""
    config = ProliferationConfig(recovery_offset=0.05, recovery_turn=0.2)
    phases = demo_phases(demo, config.dt, config.dwell)
    rng = np.random.default_rng(0)
    ep = next(e for e in (make_episode(phases, config, rng) for _ in range(20)) if e is not None)
    knocks = 0
    for _ in range(10):
        rec = recovery_episode(ep, phases, config, rng)
        if rec is None:
            continue
        j = len(ep.state) - len(rec.state)  # the episode's step the recovery starts at
        m = config.recovery_steps
        gap = np.linalg.norm(rec.T_world_ee[:, :3, 3] - ep.T_world_ee[j:, :3, 3], axis=1)
        assert gap[0] <= config.recovery_offset + 1e-9 and np.allclose(gap[0], gap[1])
        knocks += gap[0] > 0.01
        assert np.all(np.diff(gap[1:m + 2]) <= 1e-9) and gap[m + 1] < 1e-9  # back on the path, steadily
        assert len(set(ep.phase[j:j + m + 2])) == 1  # all within one phase
        assert np.allclose(rec.state[m + 1:], ep.state[j + m + 1:]) and np.allclose(rec.action[m + 1:],
                                                                                      ep.action[j + m + 1:])
        # Integrating the recovery's actions from its first pose follows it back onto the path.
        ref = phases.references[rec.phase[0]]
        T_inv = np.linalg.inv(ep.T_world_obj[ref])
        T = T_inv @ rec.T_world_ee[0]
        for a in rec.action[:m + 1]:
            T = geo.integrate_twist(T, a[:3], a[3:6], config.dt)
        assert np.allclose(T, T_inv @ ep.T_world_ee[j + m + 1], atol=1e-6)
    assert knocks >= 5
    many = proliferate(demo, replace(config, episodes=4, recoveries=2))
    assert 4 < len(many) <= 12 and all(np.isfinite(e.action).all() for e in many)


def test_a_keyposes_rotation_is_the_jaws_mean_over_the_frames_around_it():
    """Pinched fingertips give a closing axis that turns by tens of degrees frame to frame, and thumb and
    index may swap (the same jaws, half a turn about z): the mean, those counted either way and the
    strays dropped, is within a few degrees of the true grasp, where one frame is 60 deg off, and in the
    sign nearer the path's."""
    rng = np.random.default_rng(0)
    R_true = geo.axis_angle_to_matrix([np.pi, 0.0, 0.0]) @ geo.axis_angle_to_matrix([0.0, 0.0, 0.7])  # top-down
    about_z = lambda a: geo.axis_angle_to_matrix([0.0, 0.0, a])  # noqa: E731
    R = np.stack([R_true @ about_z(rng.normal(0, np.radians(20)) + (np.pi if i % 3 == 0 else 0.0))
                  for i in range(15)] + [R_true @ about_z(np.radians(60)), R_true @ about_z(np.radians(100))])
    mean = jaw_mean_rotation(R, near=R_true)
    assert np.degrees(geo.rotation_distance(mean, R_true)) < 8
    flipped = jaw_mean_rotation(R, near=R_true @ about_z(np.pi))
    assert np.degrees(geo.rotation_distance(flipped, R_true @ about_z(np.pi))) < 8


def test_the_keypose_takes_the_mean_rotation_around_its_event(demo):
    """One frame's rotation at the grasp, turned 90 deg about the gripper's z, does not turn the keypose:
    the frames around it outvote it."""
    phases = demo_phases(demo)
    close = next(e for e in demo.events if e["event"] == "close")
    odd = replace(demo, T_obj_gripper=demo.T_obj_gripper.copy())
    i = int(np.searchsorted(demo.frames, close["frame"]))
    odd.T_obj_gripper[i, :3, :3] = odd.T_obj_gripper[i, :3, :3] @ geo.axis_angle_to_matrix([0.0, 0.0, np.pi / 2])
    k0, k1 = demo_phases(odd).keyposes()[0], phases.keyposes()[0]
    assert np.degrees(geo.rotation_distance(k0[:3, :3], k1[:3, :3])) < 10
