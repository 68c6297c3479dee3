"""Runs sharded over the devices of one host (skewfit_jax/sharding.py, --devices): the grid
arithmetic, and on 4 forced host-platform CPU devices the same computation as on one."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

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
    from experiments import cli, evaluate, host_loop, pointmass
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
                                "evaluate_identical": checked["comparison"]["identical_to_the_run"]}))
""")


@pytest.mark.slow
def test_four_devices_compute_what_one_device_computes(tmp_path):
    """The point-mass quick preset (2 alphas x 2 seeds) on 1 and on 4 forced CPU devices in
    one process. The partitioned program's kernels round differently (differences of about
    one float32 ulp per operation), so: the rollout and the density pass are bit-identical,
    the refresh and the evaluation agree to 1e-6 (relative), one SAC or VAE phase of many
    updates to 1e-3; a whole run starts from the same untrained evaluation and its export,
    evaluated on one device, repeats its last evaluation exactly."""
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
    assert [r for r in one if r["chunk"] == 0] == [r for r in four if r["chunk"] == 0]
    phases = outcome["phases"]
    assert phases["rollout"] == {"carry": 0.0, "metrics": 0.0} and phases["density"]["carry"] == 0.0, phases
    for name in ("refresh", "evaluate"):
        assert max(phases[name].values()) <= 1e-6, phases
    for name in ("sac", "vae"):
        assert phases[name]["metrics"] <= 1e-3, phases
    assert outcome["evaluate_identical"], outcome


def test_too_many_devices_is_refused_before_any_work(tmp_path):
    from experiments import pointmass

    with pytest.raises(SystemExit, match=r"--devices 64: only 1 cpu device\(s\) visible"):
        pointmass.main(["--preset", "quick", "--devices", "64", "--out", str(tmp_path / "run")])
