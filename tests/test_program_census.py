"""`experiments.diagnostics.program_census`: loops, branches, calls and size of a traced program."""

import json

import jax
import jax.numpy as jnp
import pytest

from experiments.diagnostics import program_census


@jax.jit
def doubled(x):
    return 2.0 * x


def program(x):
    """One scan of 5 unrolled by 2 holding a while, a 3-way switch, `doubled` called 3 times."""
    def step(carry, _):
        carry = jax.lax.while_loop(lambda c: c.sum() < 100.0, doubled, carry)
        return carry + 1.0, None

    y = jax.lax.scan(step, x, None, length=5, unroll=2)[0]
    y = jax.lax.switch(jnp.int32(y.sum()) % 3, [lambda v: v + 1.0, lambda v: v - 1.0, doubled], y)
    return doubled(y) @ jnp.ones((3, 2))


def test_loops_branches_and_calls_are_counted():
    traced = jax.jit(program).trace(jnp.ones(3))
    census = program_census.jaxpr_census(traced.jaxpr)
    assert (census["scans"], census["whiles"], census["loops_max_depth"]) == (1, 1, 2)
    assert census["unrolled_scans"] == [{"length": 5, "unroll": 2, "depth": 0,
                                         "equations": census["unrolled_scans"][0]["equations"]}]
    assert (census["conds"], census["cond_branches"]) == (1, 3)
    calls = dict(census["most_called"])  # jnp's own jitted helpers (`%` is `remainder`) count too
    assert calls["doubled"] == 3 and census["calls"] == sum(calls.values())
    assert census["distinct_called_jaxprs"] == len(calls)  # one trace of `doubled`, reused
    assert census["dot_generals"] == 1 and census["scan_lengths"] == [(5, 1)]
    assert census["equations"] == sum(census["primitives"].values())


@pytest.mark.parametrize("length", [1, 4])
def test_a_plain_scan_is_not_reported_as_unrolled(length):
    traced = jax.jit(lambda x: jax.lax.scan(lambda c, _: (c * 2.0, None), x, None, length=length)[0]).trace(1.0)
    census = program_census.jaxpr_census(traced.jaxpr)
    assert census["scans"] == 1 and census["unrolled_scans"] == [] and census["scan_lengths"] == [(length, 1)]


def test_stablehlo_and_optimized_hlo_are_counted():
    lowered = jax.jit(program).trace(jnp.ones(3)).lower()
    hlo = program_census.stablehlo_census(lowered.as_text())
    assert hlo["while_ops"] >= 2 and hlo["case_ops"] == 1 and hlo["functions"] >= 2
    assert hlo["bytes"] == len(lowered.as_text().encode())
    text = lowered.compile().as_text()
    optimized = program_census.optimized_hlo_census(text)
    assert optimized["whiles"] == text.count(" while(") and optimized["whiles"] >= 2  # tuple-shaped ones too
    assert optimized["conditionals"] == text.count(" conditional(") == 1 and optimized["instructions"] > 10


def test_validation_names_the_value(tmp_path):
    with pytest.raises(SystemExit):
        program_census.main(["--out", str(tmp_path), "--seeds", "0"])
    with pytest.raises(SystemExit):
        program_census.main(["--out", str(tmp_path), "--alpha", "0.5"])


@pytest.mark.slow
def test_the_door_chunk_census_as_a_user_runs_it(tmp_path):
    summary = program_census.main(["--out", str(tmp_path), "--seeds", "1", "--num-envs", "1"])
    result = json.loads((tmp_path / "program_census.json").read_text())["result"]
    assert result == json.loads(json.dumps(summary["result"]))
    assert result["runs"] == 2 and result["num_envs"] == 1
    assert list(result["programs"]) == ["train_chunk", "evaluate"]
    for program in result["programs"].values():
        jaxpr = program["jaxpr"]
        assert jaxpr["scans"] > 0 and jaxpr["unrolled_scans"] == []
        assert program["stablehlo"]["while_ops"] >= jaxpr["scans"]
    assert result["programs"]["train_chunk"]["jaxpr"]["conds"] > 0  # the schedule's phases


def test_instructions_are_attributed_to_the_phase_and_part_they_came_from():
    @jax.jit
    def step(x):  # named as the env's jitted step
        return jnp.tanh(x) * 2.0 + jnp.cos(x)

    def sac(x):
        return jnp.exp(x).sum() * jnp.ones(3)

    def chunk(x):
        with jax.named_scope("rollout"):
            x = jax.lax.scan(lambda c, _: (step(c), None), x, None, length=3)[0]
        return jax.jit(sac)(x) + jax.vmap(step)(jnp.stack([x, x])).sum(0)

    text = jax.jit(chunk).trace(jnp.ones(3)).lower().compile().as_text()
    census = program_census.optimized_hlo_census(text)
    phases, parts = census["by_scope"]["phases"], census["by_scope"]["parts"]
    assert phases["rollout"] > 0 and phases["sac"] > 0 and phases["other"] > 0
    assert sum(phases.values()) == census["instructions"]
    assert parts["rollout/env_step"] > 0 and parts["other/env_step"] > 0 and "sac/env_step" not in parts
    assert program_census.scope_names("jit(a)/vmap(jvp(jit(sac)))/while/add") == ["jit(a)", "jit(sac)", "while", "add"]


def sequential_updates(x, unroll: int):
    """An outer scan of 3 (its own work: a multiply) around a scan of 6 "sac_update" steps,
    each a matrix product and an elementwise tail, `unroll` steps per loop iteration."""
    def update(carry, _):
        with jax.named_scope("sac_update"):
            return jnp.tanh(carry @ carry) + 1.0, None

    def outer(carry, _):
        return jax.lax.scan(update, carry * 2.0, None, length=6, unroll=unroll)[0], None

    return jax.lax.scan(outer, x, None, length=3)[0]


def test_the_loop_body_of_a_named_step_is_found_and_its_kernels_counted():
    """The body picked is the inner scan's (the one holding the step's ops), not the outer one;
    unrolling by 2 puts two steps in it: twice the step's kernels, the loop counter once."""
    bodies = {}
    for unroll in (1, 2):
        text = jax.jit(lambda x, unroll=unroll: sequential_updates(x, unroll)).lower(jnp.ones((4, 4))).compile().as_text()
        bodies[unroll] = program_census.loop_body_kernels(text)
        assert bodies[unroll]["vae_step"] is None  # no such scope in this program
        assert bodies[unroll]["sac_update"]["bodies_found"] == 1
    one, two = bodies[1]["sac_update"], bodies[2]["sac_update"]
    assert one["kernels"] == one["fusions"] + one["custom_calls"] + one["other_ops"] >= 2  # a dot and its tail
    step_kernels = two["kernels"] - one["kernels"]  # the second step's
    assert step_kernels >= 2 and one["kernels"] - step_kernels <= 1  # the counter's add, if not fused
