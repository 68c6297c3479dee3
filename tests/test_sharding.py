"""Runs sharded over the devices of one host (skewfit_jax/sharding.py, --devices): the grid
arithmetic, and on 4 forced host-platform CPU devices the same computation as on one."""

import json
import os
import subprocess
import sys
import textwrap

import pytest
from tree_compare import assert_rows_close

from skewfit_jax import sharding


@pytest.mark.parametrize("alphas, seeds, devices, grid", [
    (2, 3, 1, (1, 1)), (2, 3, 2, (2, 1)), (2, 3, 3, (1, 3)), (2, 3, 6, (2, 3)), (2, 4, 4, (2, 2)),
    (5, 6, 10, (5, 2)), (1, 8, 8, (1, 8))])
def test_the_runs_split_as_a_grid_over_alphas_and_seeds(alphas, seeds, devices, grid):
    a, s = sharding.grid_shape(alphas, seeds, devices)
    assert (a, s) == grid and a * s == devices and alphas % a == 0 and seeds % s == 0


def test_a_device_count_that_does_not_fit_names_the_counts_that_do():
    with pytest.raises(ValueError, match=r"devices=4: 2 alphas x 3 seeds .* device counts that fit: \[1, 2, 3, 6\]"):
        sharding.grid_shape(2, 3, 4)
    with pytest.raises(ValueError, match="devices=0 must be an int >= 1"):
        sharding.grid_shape(2, 3, 0)


SCRIPT = textwrap.dedent("""
    import json, os, sys
    import jax
    import numpy as np
    assert len(jax.devices()) == 4, jax.devices()
    from experiments import evaluate, pointmass
    from experiments.runner import cli, host_loop
    out = sys.argv[1]
    base = ["--preset", "quick", "--seeds", "2", "--alpha", "-0.5", "0", "--env-steps", "2000"]
    one = pointmass.main(base + ["--devices", "1", "--out", os.path.join(out, "one")])
    four = pointmass.main(base + ["--devices", "4", "--out", os.path.join(out, "four")])
    rows = {name: [json.loads(line) for line in open(os.path.join(out, name, "metrics.jsonl"))]
            for name in ("one", "four")}
    checked = evaluate.main([os.path.join(out, "four")])  # a 4-device run's export on one device

    # Each phase alone, from the same carry, on 1 and on 4 devices: the largest difference.
    args = cli.parse_args(cli.build_parser("pointmass", "", [-0.5, 0.0]), base + ["--out", os.path.join(out, "x")])
    task = pointmass.build_task(args)
    trainers = [host_loop.make_trainer(task, args.alpha, jax.devices()[:n]) for n in (1, 4)]
    carries = [t.init(jax.random.PRNGKey(0), 2) for t in trainers]
    carries = [t.phases["rollout"](c)[0] for t, c in zip(trainers, carries)]  # a filled buffer
    def largest_difference(a, b):
        worst = 0.0
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            x, y = np.asarray(x), np.asarray(y)
            if x.size and x.dtype.kind == "f":
                worst = max(worst, float(np.nanmax(np.abs(x - y) / (1.0 + np.abs(x)))))
            elif not np.array_equal(x, y):
                worst = float("inf")
        return worst
    phases = {}
    for name in ("rollout", "sac", "vae", "refresh", "density", "evaluate"):
        results = [t.phases[name](jax.tree.map(lambda leaf: leaf.copy(), c)) for t, c in zip(trainers, carries)]
        phases[name] = {"carry": largest_difference(results[0][0], results[1][0]),
                        "metrics": largest_difference(results[0][1], results[1][1])}
    print("RESULT", json.dumps({"rows": [rows["one"], rows["four"]], "phases": phases,
                                "devices": [one["runtime"]["devices_used"], four["runtime"]["devices_used"]],
                                "evaluate_agrees": checked["comparison"]["agrees_with_the_run"]}))
""")


@pytest.mark.slow
def test_four_devices_compute_what_one_device_computes(tmp_path):
    """The point-mass quick preset (2 alphas x 2 seeds) on 1 and on 4 forced CPU devices in
    one process. The partitioned program's kernels round differently (differences of about
    one float32 ulp per operation), so: the rollout, the density pass, the refresh and the
    evaluation agree to 1e-6 (relative), one SAC or VAE phase of many updates to 1e-3; a
    whole run starts from the same untrained evaluation (to 1e-6) and its export, evaluated
    on one device, repeats its last evaluation to evaluate.REPEAT_RTOL."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
    result = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], capture_output=True, text=True,
                            timeout=1200, env=env)
    lines = [line for line in result.stdout.splitlines() if line.startswith("RESULT ")]
    assert result.returncode == 0 and lines, result.stdout[-2000:] + result.stderr[-4000:]
    outcome = json.loads(lines[-1][len("RESULT "):])
    assert outcome["devices"] == [1, 4]
    one, four = outcome["rows"]
    assert len(one) == len(four) == 3 * 4
    assert_rows_close([r for r in four if r["chunk"] == 0], [r for r in one if r["chunk"] == 0], rtol=1e-6,
                      atol=1e-7, why="one device and four are two programs")
    phases = outcome["phases"]
    for name in ("rollout", "refresh", "evaluate"):
        assert max(phases[name].values()) <= 1e-6, phases
    assert phases["density"]["carry"] <= 1e-6, phases
    for name in ("sac", "vae"):
        assert phases[name]["metrics"] <= 1e-3, phases
    assert outcome["evaluate_agrees"], outcome


def test_too_many_devices_is_refused_before_any_work(tmp_path):
    from experiments import pointmass

    with pytest.raises(SystemExit, match=r"--devices 64: only 1 cpu device\(s\) visible"):
        pointmass.main(["--preset", "quick", "--devices", "64", "--out", str(tmp_path / "run")])


LAYOUT_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax
    import jax.numpy as jnp
    import numpy as np
    import skewfit_jax.eval_goals
    from envs_mjx.base import Goal
    from experiments.runner import cli, host_loop, presets
    from skewfit_jax import learner, sharding
    from skewfit_jax.learner.carry import keeping_layout, run_mesh_of
    # A layout needs the evaluation goals' shapes, not their values: zeros instead of
    # simulating and rendering them (the slowest part of building a task).
    skewfit_jax.eval_goals.make_eval_goal_set = lambda env, rng, n: Goal(
        sim_state=jnp.zeros((n, env.sim_state_size), jnp.float32), image=jnp.zeros((n, *env.image_shape), jnp.uint8))
    result = {}
    for name in ("door", "pusher", "pickup"):
        parser = presets.parser(name, "")
        args = cli.parse_args(parser, ["--preset", "quick", "--out", "unused"])
        task = presets.build_image_task(name, args)
        result[name] = {}
        one = host_loop.make_trainer(task, args.alpha)
        shapes = jax.eval_shape(lambda key: learner.init_grid(one.spec, key, jnp.asarray(args.alpha), args.seeds),
                                jax.random.PRNGKey(0))  # the carry's leaves, whatever the devices
        for count in (2, 4):
            trainer = host_loop.make_trainer(task, args.alpha, jax.devices()[:count])
            carry = jax.tree.map(lambda leaf: np.zeros(leaf.shape, leaf.dtype), shapes)
            mesh = run_mesh_of(trainer.spec, carry)
            carry = sharding.place_carry(carry, mesh)  # as trainer.init places its carry
            empty = [leaf.shape for leaf in jax.tree.leaves(carry) if leaf.size == 0]
            # The chunk's programs return the carry through `keeping_layout`: a program that only
            # passes it through has the same boundary, compiles in seconds, and must accept
            # its own output again, as each chunk takes the last one's.
            passing = jax.jit(keeping_layout(trainer.spec, lambda c: (c, {}), "pass"), donate_argnums=0)
            compiled = passing.lower(carry).compile()
            carry, _ = compiled(carry)
            carry, _ = compiled(carry)  # raised "compiled for input shardings that disagree" before
            wanted = sharding.carry_shardings(carry, mesh)
            mismatched = sum(not leaf.sharding.is_equivalent_to(want, leaf.ndim)
                             for leaf, want in zip(jax.tree.leaves(carry), jax.tree.leaves(wanted)))
            result[name][count] = {"empty_leaves": len(empty), "mismatched": mismatched,
                                   "split": sum(len(leaf.sharding.device_set) == count and leaf.size > 0
                                                for leaf in jax.tree.leaves(carry.runs))}
    print("RESULT", json.dumps(result))
""")


@pytest.mark.slow
def test_the_image_tasks_carry_keeps_its_layout_over_two_and_four_devices():
    """Door, Pusher and Pickup's carries hold zero-size MJX leaves ([A, S, E, 0] `act`,
    `eq_active`, ...): a program returns those replicated whatever it was asked, so they are
    placed replicated too, and a compiled chunk program accepts the carry it returned."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
    result = subprocess.run([sys.executable, "-c", LAYOUT_SCRIPT], capture_output=True, text=True, timeout=1200,
                            env=env)
    lines = [line for line in result.stdout.splitlines() if line.startswith("RESULT ")]
    assert result.returncode == 0 and lines, result.stdout[-2000:] + result.stderr[-4000:]
    outcome = json.loads(lines[-1][len("RESULT "):])
    for name in ("door", "pusher", "pickup"):
        for count in ("2", "4"):
            measured = outcome[name][count]
            assert measured["empty_leaves"] > 0 and measured["mismatched"] == 0 and measured["split"] > 10, outcome


DOOR_SCRIPT = textwrap.dedent("""
    import json, os, sys
    import jax
    from experiments import door
    out, flags = sys.argv[1], sys.argv[2:]
    base = ["--preset", "quick", "--env-steps", "1000", "--video-every", "0"] + flags
    summary = door.main(base + ["--out", out])
    print("RESULT", json.dumps({"devices": summary["runtime"]["devices_used"], "visible": len(jax.devices())}))
""")


def run_door(folder, device_count, flags=()):
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={device_count}").strip()
    result = subprocess.run([sys.executable, "-c", DOOR_SCRIPT, str(folder), *flags], capture_output=True, text=True,
                            timeout=1500, env=env)
    lines = [line for line in result.stdout.splitlines() if line.startswith("RESULT ")]
    assert result.returncode == 0 and lines, result.stdout[-2000:] + result.stderr[-4000:]
    rows = [json.loads(line) for line in open(os.path.join(folder, "metrics.jsonl"))]
    return json.loads(lines[-1][len("RESULT "):]), rows


@pytest.mark.slow
def test_door_quick_on_two_devices_by_default_matches_one_device(tmp_path):
    """`python -m experiments.door --preset quick --seeds 1` on a host of 2 devices shards its
    2 runs over both by default (it crashed after compiling before) and, to 1,000 env steps
    (rollout, MLE VAE batches, refresh, density pass and skew weights from 1,000, SAC in the
    last iteration), computes what one device computes. The partitioned program's kernels
    round differently, and training amplifies that: the untrained evaluation (chunk 0) to
    relative 1e-5, chunk 1 to 5e-3, chunk 2 (after SAC updates) to 20 % (measured on a 2-core
    AMD EPYC: 0, 5e-4 and 2 %). Each phase's own agreement: the point-mass test above."""
    two, rows_two = run_door(tmp_path / "two", 2, ["--seeds", "1"])
    one, rows_one = run_door(tmp_path / "one", 2, ["--seeds", "1", "--devices", "1"])
    assert (two["devices"], two["visible"], one["devices"]) == (2, 2, 1)
    assert len(rows_one) == len(rows_two) == 3 * 2
    tolerance = {0: 1e-5, 1: 5e-3}
    for a, b in zip(rows_one, rows_two):
        assert a.keys() == b.keys() and (a["chunk"], a["seed"], a["alpha"]) == (b["chunk"], b["seed"], b["alpha"])
        for key, value in a.items():
            if isinstance(value, float) and isinstance(b[key], float):
                assert value == pytest.approx(b[key], rel=tolerance.get(a["chunk"], 0.2), abs=1e-6), (key, a, b)
            else:
                assert value == b[key], (key, a, b)
