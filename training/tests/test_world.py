import numpy as np

from cvp_train import world


def test_expert_demos_succeed_and_pass_the_hub():
    rng = np.random.default_rng(0)
    for i in range(3):
        for j in range(3):
            s, g = world.sample_task(rng, i, j)
            fr, ac, st = world.expert_demo(rng, s, g)
            assert fr.shape[1:] == (64, 64, 3) and fr.dtype == np.uint8
            assert len(ac) == len(fr) - 1 and ac.shape[1] == 8
            ee = np.stack([x.ee for x in st])
            assert np.min(np.hypot(ee[:, 0], ee[:, 1])) < world.HUB_RADIUS
            fin, _ = world.execute(s, ac)
            assert world.success(fin, g)


def test_straight_line_collides_for_most_pairs():
    # the direct start->goal line hits a wall except for the middle row: demos must go via the hub
    for i in range(3):
        for j in range(3):
            s, g = world.START_NOMINAL[i], world.GOAL_NOMINAL[j]
            acts = [world.pose_action(s + (g - s) * k / 20, 0.0) for k in range(1, 21)]
            fin, _ = world.execute(s, acts)
            straight_ok = not fin.collided
            assert straight_ok == (i == 1 and j == 1), (i, j)


def test_simulator_semantics():
    s = world.initial_state(np.array([-0.38, 0.25]))
    s1 = world.step(s, world.pose_action(np.array([-0.38, 0.25]), 0.0))
    assert s1.held and not s1.collided
    s2 = world.step(s1, world.pose_action(np.array([0.0, 0.25]), 0.0))  # moves at most MAX_STEP
    assert abs(s2.ee[0] - (-0.38 + world.MAX_STEP)) < 1e-9 and np.allclose(s2.cube, s2.ee)
    s3 = world.step(s2, world.pose_action(s2.ee + np.array([0.1, 0.0]), 1.0))
    assert not s3.held and s3.collided  # x = -0.18 +- radius touches the left wall
    img = world.render(s1)
    assert img.shape == (64, 64, 3)
    assert not np.array_equal(world.render(s), img)  # gripper state is visible


def test_approach_demos_start_away_from_the_cube_and_grasp_it():
    """TrainConfig.approach_fraction: the open gripper starts 3 cm .. radius from a cube that may
    lie beyond the usual start poses, moves to it without a collision, then carries it as usual."""
    from cvp_train import data

    rng = np.random.default_rng(1)
    for i in range(3):
        s = world.sample_pose(rng, world.START_NOMINAL[i], world.POSE_RADIUS + 0.10)
        if world.collides(s):
            continue
        g = world.sample_pose(rng, world.GOAL_NOMINAL[i])
        a = world.approach_start(rng, s, 0.10)
        assert 0.03 - 1e-9 <= np.hypot(*(a - s)) <= 0.10 + 1e-9
        fr, ac, st = world.expert_demo(rng, s, g, approach_from=a)
        assert np.allclose(st[0].ee, a) and not st[0].held and st[0].grip == 1.0
        assert all(x.grip == 1.0 for x in st[: int(np.ceil(np.hypot(*(a - s)) / 0.085))])
        assert world.success(st[-1], g) and not any(x.collided for x in st)
    # some demos approach, the rest are the plain ones; without approach demos the data is as before
    mixed = data.generate(10, 5, world.DemoConfig(approach_fraction=0.5))
    starts = mixed.states[mixed.offsets[:-1]]
    away = np.hypot(starts[:, 0] - starts[:, 3], starts[:, 1] - starts[:, 4]) > 0.02
    assert 0 < away.sum() < len(away)
    plain, default = data.generate(2, 5, world.DemoConfig(approach_fraction=0.0)), data.generate(2, 5)
    assert np.array_equal(plain.frames, default.frames) and np.array_equal(plain.actions, default.actions)


def test_recovery_demos_start_closed_on_the_way_and_go_back_for_the_cube():
    """TrainConfig.recovery_fraction: the gripper starts closed and empty on the expert's way from a
    start pose to the hub (past the left gap: back through it), opens, grasps the cube and carries it."""
    from cvp_train import data

    rng = np.random.default_rng(3)
    past_gap = 0
    for k in range(30):
        i = k % 3
        closed_at = world.sample_pose(rng, world.START_NOMINAL[i])
        while world.collides(s := world.sample_pose(rng, world.START_NOMINAL[i], world.POSE_RADIUS + 0.10)):
            pass
        g = world.sample_pose(rng, world.GOAL_NOMINAL[i])
        ee0, via = world.recovery_start(rng, closed_at)
        assert ee0[0] <= 0.0 + 1e-9 and (ee0[0] > -world.GATE_X) == bool(via)
        past_gap += bool(via)
        fr, ac, st = world.expert_demo(rng, s, g, approach_from=ee0, closed=True, via=via)
        assert np.allclose(st[0].ee, ee0) and st[0].grip == 0.0 and not st[0].held
        assert ac[0][7] == 1.0 and np.allclose(ac[0][:2], ee0)  # opens where it is first
        assert world.success(st[-1], g) and not any(x.collided for x in st)
    assert 0 < past_gap < 30
    mixed = data.generate(10, 5, world.DemoConfig(recovery_fraction=0.5))
    closed = mixed.states[mixed.offsets[:-1]][:, 2] < 0.5
    assert 0 < closed.sum() < len(closed)


def test_grasp_offset_demos_carry_the_cube_not_the_gripper_to_the_goal():
    """TrainConfig.grasp_offset_fraction: the open gripper starts off the cube's centre and grasps it
    there; the cube follows the expert's way with the gripper beside it, lands on the goal pose, and
    the last frame is the usual goal image (the open gripper moves onto the cube after the release)."""
    from cvp_train import data

    rng = np.random.default_rng(7)
    cfg = world.DemoConfig(grasp_offset_fraction=1.0)
    for k in range(30):
        i = k % 3
        s, g = world.sample_task(rng, i, i)
        off = world.grasp_offset(rng, cfg)
        assert np.hypot(*off) <= world.GRASP_RADIUS
        fr, ac, st = world.expert_demo(rng, s, g, cfg, offset=off)
        assert np.allclose(st[0].ee, s + off) and not st[0].held and st[0].grip == 1.0
        assert all(np.allclose(a[:2], s + off) for a in ac[:np.argmax(ac[:, 7] < 1.0) + 1])  # no move before the grasp
        held = [x for x in st if x.held]
        assert held and all(np.allclose(x.ee - x.cube, off) for x in held)
        released = next(x for a, x in zip(st, st[1:]) if a.held and not x.held)
        assert np.allclose(released.cube, g) and np.allclose(released.ee, g + off)
        assert world.success(st[-1], g) and not any(x.collided for x in st)
        assert np.array_equal(fr[-1], world.render(world.goal_state(g)))
    mixed = data.generate(10, 5, world.DemoConfig(grasp_offset_fraction=0.5))
    first_held = [d[d[:, 5] > 0.5][0] for d in np.split(mixed.states, mixed.offsets[1:-1])]
    off_centre = [np.hypot(*(x[:2] - x[3:5])) > 1e-4 for x in first_held]
    assert 0 < sum(off_centre) < len(off_centre)
    plain, default = data.generate(2, 5, world.DemoConfig(grasp_offset_fraction=0.0)), data.generate(2, 5)
    assert np.array_equal(plain.frames, default.frames) and np.array_equal(plain.actions, default.actions)


def test_the_demo_bundles_recipe_is_the_default_config():
    """Options added since bundles/demo was built default to what it was built with: the manifest
    table of the default TrainConfig is the bundle's [training.config], and its data is unchanged."""
    import pathlib
    import tomllib

    from cvp_train import export, train

    root = pathlib.Path(__file__).resolve().parents[2]
    manifest = tomllib.loads((root / "bundles" / "demo" / "bundle.toml").read_text())
    assert export.config_table(train.TrainConfig()) == manifest["training"]["config"]
    # and its safety profile is the one export writes (walls as keep-out boxes included)
    assert tomllib.loads(export.demo_safety_table())["safety"] == manifest["safety"]
    walls = [(z["min"][0], z["min"][1], z["max"][0], z["max"][1]) for z in manifest["safety"]["keep_out"]]
    assert np.allclose(walls, world.WALLS)
