"""What the fused learner's chunk programs are made of: loops, branches, calls and their size.

    python -m experiments.diagnostics.program_census --out DIR [--task door|pusher|pickup]
        [--seeds 3] [--alpha -0.5 0] [--num-envs 5] [--compile]
        [--method skewfit|rig|her|count|icm|discern-g|discern|autogoal-gan]
        [--programs chunk|phases] [--scan-unroll U] [--flat-optimizer-state off|on]

Traces and lowers the two programs a chunk of training runs, `Trainer.train_chunk` and
`Trainer.evaluate` (every episode a policy plays), of the task's paper program (the shapes of the experiment's own program;
nothing runs) and counts, in each one's jaxpr (what JAX traced, the same on every backend):
  - every loop: each `scan` with its length and `unroll` (a scan with unroll > 1 is code
    XLA compiles once per unrolled step), each `while`;
  - every `cond` with its number of branches (each branch is compiled);
  - every call of a jitted function (`pjit`), how many are distinct, and which are called
    most: a function traced k times is compiled k times unless XLA dedupes it;
  - equations in all, and the matrix products and convolutions among them;
and, in the StableHLO text handed to XLA: its size, functions, while and case ops (more
while ops than the jaxpr's loops: the lowering of random bits and of `searchsorted` adds its own).
`--compile` also compiles each on this machine's backend, one after the other: the compile
time and the optimized HLO's instructions, fusions, while loops and conditionals
(backend-specific), and the kernels of one trip through the bodies of the sequential loops
(`loop_body_kernels`: the VAE's batch loop, `vae_step`, and SAC's update scan, `sac_update`:
fusions + custom calls + the other ops that do work; what `--scan-unroll` and
`--flat-optimizer-state` change).
Writes DIR/program_census.json and prints a summary.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import time

import jax
from jax.extend import core as jax_core

from experiments.diagnostics.paper_task import TASKS, paper_task

LOOP_PRIMITIVES = ("scan", "while")


def jaxpr_census(closed_jaxpr) -> dict:
    """Counts over `closed_jaxpr` and every jaxpr nested in it, each occurrence counted (a
    function called twice counts twice, as it is traced and lowered twice)."""
    primitives = collections.Counter()
    scans, while_depths, conds = [], [], []
    calls = collections.Counter()
    distinct_calls = set()

    def walk(jaxpr, depth: int) -> None:
        for eqn in jaxpr.eqns:
            name = eqn.primitive.name
            primitives[name] += 1
            if name == "scan":
                scans.append({"length": int(eqn.params["length"]), "unroll": int(eqn.params["unroll"]),
                              "depth": depth, "equations": len(eqn.params["jaxpr"].jaxpr.eqns)})
            elif name == "while":
                while_depths.append(depth)
            elif name == "cond":
                conds.append({"branches": len(eqn.params["branches"]), "depth": depth})
            elif name in ("pjit", "jit"):
                calls[str(eqn.params["name"])] += 1
                distinct_calls.add(id(eqn.params["jaxpr"]))
            nested = depth + (name in LOOP_PRIMITIVES)
            for sub in jax_core.jaxprs_in_params(eqn.params):
                walk(sub, nested)

    walk(closed_jaxpr.jaxpr, 0)
    unrolled = [scan for scan in scans if scan["unroll"] > 1]
    return {
        "equations": sum(primitives.values()),
        "dot_generals": primitives["dot_general"],
        "convolutions": primitives["conv_general_dilated"],
        "scans": len(scans), "whiles": len(while_depths), "loops_max_depth": max(
            [scan["depth"] + 1 for scan in scans] + [depth + 1 for depth in while_depths], default=0),
        "unrolled_scans": unrolled,
        "conds": len(conds), "cond_branches": sum(cond["branches"] for cond in conds),
        "calls": sum(calls.values()), "distinct_called_jaxprs": len(distinct_calls),
        "most_called": calls.most_common(10),
        "scan_lengths": sorted(collections.Counter(scan["length"] for scan in scans).items()),
        "primitives": dict(primitives.most_common()),
    }


def stablehlo_census(text: str) -> dict:
    """Size and structure of a StableHLO module's text (`Lowered.as_text()`)."""
    return {
        "bytes": len(text.encode()),
        "lines": text.count("\n") + 1,
        "functions": len(re.findall(r"^\s*func\.func\b", text, flags=re.M)),
        "while_ops": len(re.findall(r"\bstablehlo\.while\b", text)),
        "case_ops": len(re.findall(r"\bstablehlo\.case\b", text)),
        "calls": len(re.findall(r"\b(?:func\.)?call @", text)),
        "custom_calls": len(re.findall(r"\bstablehlo\.custom_call\b", text)),
    }


# The learner's phases as they appear in op names: `jit(name)` of `learner.schedule._phase_if` and of
# the evaluation program, the rollout's `jax.named_scope`; and inside them the env's step (jitted once per env,
# `learner.traced_once`) and the VAE's encoder and decoder (flax module scopes).
PHASE_SCOPES = {"rollout": "rollout", "jit(sac)": "sac", "jit(vae)": "vae", "jit(skew_refresh)": "skew_refresh",
                "jit(evaluate)": "evaluate"}
PART_SCOPES = {"jit(step)": "env_step", "encoder": "encoder", "decoder": "decoder"}
TRANSFORM_PREFIXES = ("vmap(", "jvp(", "transpose(", "checkpoint(", "remat(")


def scope_names(op_name: str) -> list[str]:
    """The names along an HLO op name without JAX's transformations around them:
    "jit(train_chunk)/vmap(jit(sac))/while/body/add" -> ["jit(train_chunk)", "jit(sac)", "while", "body", "add"]."""
    names = []
    for part in op_name.split("/"):
        while part.startswith(TRANSFORM_PREFIXES) and part.endswith(")"):
            part = part[part.index("(") + 1:-1]
        names.append(part)
    return names


# `%name = SHAPE opcode(operands), ..., metadata={op_name="..." ...}`; a tuple SHAPE holds
# spaces: "(s32[], f32[3]{0})". Groups: the opcode, the op name ("" where XLA gave none).
INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%[\w.\-]+ = .+? ([a-z][\w\-]*)\((?:.*?op_name=\"([^\"]*)\")?", re.M)


def instructions_by_scope(op_names: list[str]) -> dict:
    """Optimized-HLO instructions (given by their op names) per phase (the outermost of
    `PHASE_SCOPES` on the op name, "other" outside them, "no op name" for instructions XLA made
    without one) and, within the phases, those of the MJX step, the encoder and the decoder
    (the outermost of `PART_SCOPES`)."""
    phases, parts = collections.Counter(), collections.Counter()
    for op_name in op_names:
        if not op_name:
            phases["no op name"] += 1
            continue
        names = scope_names(op_name)[:-1]  # the last name is the primitive's
        phase = next((PHASE_SCOPES[name] for name in names if name in PHASE_SCOPES), "other")
        phases[phase] += 1
        part = next((PART_SCOPES[name] for name in names if name in PART_SCOPES), None)
        if part is not None:
            parts[f"{phase}/{part}"] += 1
    return {"phases": dict(phases.most_common()), "parts": dict(parts.most_common())}


# The sequential loops whose bodies `loop_body_kernels` reports: the `jax.named_scope` each body's
# step is traced under (`learner.iteration.train_vae`, `sac.sac_update_block`).
LOOP_BODY_SCOPES = ("vae_step", "sac_update")
# Opcodes that launch nothing of their own: structure, or control flow whose bodies count instead.
NOT_KERNELS = ("parameter", "constant", "get-tuple-element", "tuple", "bitcast", "while", "conditional", "call",
               "after-all", "opt-barrier", "partition-id", "replica-id")
COMPUTATION_HEADER = re.compile(r"^(?:ENTRY\s+)?%([\w.\-]+)\s.*\{\s*$")
CALLED = re.compile(r"\b(?:body|condition|to_apply|true_computation|false_computation)=%([\w.\-]+)"
                    r"|\bbranch_computations=\{([^}]*)\}")


def hlo_computations(text: str) -> dict:
    """{computation name: [(opcode, op name, the instruction's line)]} of an optimized HLO text."""
    computations, current = {}, None
    for line in text.splitlines():
        header = COMPUTATION_HEADER.match(line)
        if header:
            current = computations.setdefault(header.group(1), [])
            continue
        if line.startswith("}"):
            current = None
            continue
        match = INSTRUCTION.match(line)
        if current is not None and match:
            current.append((match.group(1), match.group(2) or "", line))
    return computations


def _kernels_of(computations: dict, name: str, seen: frozenset = frozenset()) -> dict:
    """Kernel-like instructions of one trip through computation `name`: its fusions, custom
    calls and other ops that do work (not `NOT_KERNELS`), plus those of the loop bodies,
    conditions and branches it calls (each counted once: one trip, one branch each)."""
    counts = collections.Counter()
    for opcode, _, line in computations.get(name, []):
        if opcode == "fusion":
            counts["fusions"] += 1
        elif opcode == "custom-call":
            counts["custom_calls"] += 1
        elif opcode not in NOT_KERNELS:
            counts["other_ops"] += 1
        if opcode in ("while", "conditional", "call"):
            counts["nested_control_flow"] += 1
            for single, branches in CALLED.findall(line):
                for callee in [single] if single else [b.strip().lstrip("%") for b in branches.split(",")]:
                    if callee and callee not in seen:
                        for key, value in _kernels_of(computations, callee, seen | {name}).items():
                            counts[key] += value
    return counts


def loop_body_kernels(text: str, scopes: tuple[str, ...] = LOOP_BODY_SCOPES) -> dict:
    """{scope: {"body", "kernels", "fusions", "custom_calls", "other_ops", "nested_control_flow",
    "bodies_found"}} for each scope: the while body of an optimized HLO text that holds the
    most instructions traced under that `jax.named_scope` (the loop that runs the step: the
    VAE's batch loop, SAC's update scan); kernels = fusions + custom calls + other ops of one
    trip through it (nested loops once). A body with `unroll` steps holds that many. None
    where no while body holds the scope."""
    computations = hlo_computations(text)
    bodies = set()
    for instructions in computations.values():
        for opcode, _, line in instructions:
            if opcode == "while":
                bodies.update(re.findall(r"\bbody=%([\w.\-]+)", line))
    result = {}
    for scope in scopes:
        scoped = {body: sum(scope in scope_names(op_name) for _, op_name, _ in computations.get(body, []))
                  for body in bodies}
        holding = {body: count for body, count in scoped.items() if count}
        if not holding:
            result[scope] = None
            continue
        body = max(holding, key=lambda name: (holding[name], name))
        counts = _kernels_of(computations, body)
        result[scope] = {"body": body, "kernels": counts["fusions"] + counts["custom_calls"] + counts["other_ops"],
                         "fusions": counts["fusions"], "custom_calls": counts["custom_calls"],
                         "other_ops": counts["other_ops"], "nested_control_flow": counts["nested_control_flow"],
                         "bodies_found": len(holding)}
    return result


def optimized_hlo_census(text: str) -> dict:
    """Counts in an optimized HLO module's text (`Compiled.as_text()`), after XLA's passes, and
    the kernels of the sequential loops' bodies (`loop_body_kernels`)."""
    instructions = INSTRUCTION.findall(text)  # [(opcode, op name)]
    kinds = collections.Counter(opcode for opcode, _ in instructions)
    return {"bytes": len(text.encode()), "computations": len(re.findall(r"^\S.*\{\s*$", text, flags=re.M)),
            "instructions": len(instructions), "fusions": kinds["fusion"], "whiles": kinds["while"],
            "conditionals": kinds["conditional"], "custom_calls": kinds["custom-call"],
            "by_scope": instructions_by_scope([op_name for _, op_name in instructions]),
            "loop_bodies": loop_body_kernels(text)}


def census_of_program(program, args: tuple, compile_program: bool) -> dict:
    """The census of one jitted program for its arguments `args` (arrays or shape structs):
    trace and lower times, jaxpr and StableHLO counts and, when `compile_program`, its compile
    time and optimized HLO."""
    start = time.perf_counter()
    traced = program.trace(*args)
    trace_s = time.perf_counter() - start
    lowered = traced.lower()
    result = {"trace_s": trace_s, "lower_s": time.perf_counter() - start - trace_s,
              "jaxpr": jaxpr_census(traced.jaxpr), "stablehlo": stablehlo_census(lowered.as_text())}
    if compile_program:
        start = time.perf_counter()
        compiled = lowered.compile()
        result["compile_s"] = time.perf_counter() - start
        result["optimized_hlo"] = optimized_hlo_census(compiled.as_text())
    return result


LOOP_PHASES = ("sac", "vae")  # `--programs phases`: the phases that hold the sequential loops, alone


def census_of_chunk(task_name: str, num_seeds: int, alphas: list[float], num_envs: int | None,
                    compile_program: bool, method: str = "skewfit",
                    programs_of: str = "chunk", **speed_options) -> dict:
    """The census of each of the chunk's programs (`train_chunk`, `evaluate`), traced in that order
    (the evaluation reuses the traces of the env step the chunk made); with programs_of="phases"
    of the `LOOP_PHASES` alone instead (`Trainer.phases`: no env step, a far smaller compile).
    speed_options: `paper_task.SPEED_OPTIONS` (e.g. scan_unroll=4, flat_optimizer_state="on")."""
    from skewfit_jax import learner

    if programs_of not in ("chunk", "phases"):
        raise ValueError(f"programs_of={programs_of!r} must be 'chunk' or 'phases'")
    task = paper_task(task_name, num_envs, method=method, **speed_options)
    config = task.learner_config
    trainer = learner.make_train(config, task.env, task.model, task.sac_config, task.eval_goals, alphas)
    carry = jax.eval_shape(lambda key: trainer.init(key, num_seeds), jax.random.PRNGKey(0))
    snapshots = jax.eval_shape(lambda c: learner.chunk_end(trainer.spec, c)[0], carry)
    chosen = ({"train_chunk": (trainer.train_chunk, (carry,)),
               "evaluate": (trainer.evaluate, (snapshots, learner.own_evaluation(trainer.spec, 0)))}
              if programs_of == "chunk" else {f"phase_{name}": (trainer.phases[name], (carry,)) for name in LOOP_PHASES})
    programs = {name: census_of_program(program, args, compile_program) for name, (program, args) in chosen.items()}
    result = {"task": task_name, "method": method, "seeds": num_seeds, "alphas": alphas, "runs": num_seeds * len(alphas),
              "num_envs": config.num_envs, "programs": programs,
              "programs_of": programs_of, "scan_unroll": task.sac_config.scan_unroll,
              "vae_loop_unroll": config.vae_loop_unroll, "flat_optimizer_state": speed_options.get("flat_optimizer_state")}
    if compile_program:
        result["backend"] = jax.default_backend()
        result["compile_s"] = sum(program["compile_s"] for program in programs.values())
        result["instructions"] = sum(program["optimized_hlo"]["instructions"] for program in programs.values())
    return result


def summary_line(name: str, result: dict, backend: str | None = None) -> str:
    """One program's census (`census_of_program`) in a line."""
    jaxpr, hlo = result["jaxpr"], result["stablehlo"]
    line = (f"{name}: traced in {result['trace_s']:.1f}s, "
            f"lowered in {result['lower_s']:.1f}s; {jaxpr['equations']:,} equations, {jaxpr['scans']} scans + "
            f"{jaxpr['whiles']} whiles (nested {jaxpr['loops_max_depth']} deep, {len(jaxpr['unrolled_scans'])} "
            f"unrolled), {jaxpr['conds']} conds ({jaxpr['cond_branches']} branches), {jaxpr['calls']:,} calls of "
            f"{jaxpr['distinct_called_jaxprs']:,} distinct jaxprs, {jaxpr['dot_generals']} dot_generals, "
            f"{jaxpr['convolutions']} convolutions; StableHLO {hlo['bytes'] / 1e6:.1f} MB, {hlo['functions']} "
            f"functions, {hlo['while_ops']} while, {hlo['case_ops']} case")
    if "compile_s" in result:
        optimized = result["optimized_hlo"]
        bodies = ", ".join(f"{scope} {'-' if body is None else body['kernels']}"
                           for scope, body in optimized["loop_bodies"].items())
        line += (f"; compiled ({backend}) in {result['compile_s']:.1f}s: {optimized['instructions']:,} "
                 f"instructions, {optimized['fusions']:,} fusions, {optimized['whiles']} while, "
                 f"{optimized['conditionals']} conditional; loop-body kernels {bodies}")
    return line


def main(argv=None) -> dict:
    from skewfit_jax import runtime

    parser = argparse.ArgumentParser(prog="python -m experiments.diagnostics.program_census", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    parser.add_argument("--out", required=True)
    parser.add_argument("--task", choices=TASKS, default="door")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--alpha", type=float, nargs="+", default=[-0.5, 0.0],
                        help="the alpha axis (default -0.5 0: Skew-Fit and RIG, the experiments' program shape)")
    parser.add_argument("--num-envs", type=int, default=5, help="envs per run (the Door experiment's 5)")
    parser.add_argument("--compile", action="store_true", help="also compile it on this backend (slow on CPU)")
    from experiments.runner import methods

    parser.add_argument("--method", choices=methods.METHODS, default="skewfit",
                        help="the comparison method's program (experiments/runner/methods.py); a method without "
                             "skewing takes --alpha 0")
    parser.add_argument("--programs", choices=("chunk", "phases"), default="chunk",
                        help="chunk (default): the chunk's programs (train_chunk, evaluate); phases: the SAC and VAE "
                             "phases alone (no env step: a quick compile of the sequential loops, with --compile)")
    parser.add_argument("--scan-unroll", type=int, default=None, metavar="U",
                        help="SAC updates and VAE batches per iteration of their loops (the experiments' option)")
    parser.add_argument("--flat-optimizer-state", choices=("off", "on"), default="off",
                        help="Adam over one flat vector per network (the experiments' option)")
    args = parser.parse_args(argv)
    if args.scan_unroll is not None and args.scan_unroll < 1:
        parser.error(f"--scan-unroll={args.scan_unroll} must be >= 1")
    if not methods.DEFINITIONS[args.method].skews and args.alpha != [0.0]:
        parser.error(f"--method {args.method}: --alpha={args.alpha}: it trains α = 0 only (pass --alpha 0)")
    if args.seeds < 1 or args.num_envs < 1:
        parser.error(f"--seeds={args.seeds} and --num-envs={args.num_envs} must be >= 1")
    if any(not -1.0 <= alpha <= 0.0 for alpha in args.alpha) or len(set(args.alpha)) != len(args.alpha):
        parser.error(f"--alpha={args.alpha} must be distinct values in [-1, 0]")
    settings = runtime.configure_jax("highest")
    if args.compile:  # a compile time, not a cache read
        jax.config.update("jax_enable_compilation_cache", False)
    try:
        result = census_of_chunk(args.task, args.seeds, args.alpha, args.num_envs, args.compile, args.method,
                                 args.programs, scan_unroll=args.scan_unroll,
                                 flat_optimizer_state=args.flat_optimizer_state)
    except (ValueError, SystemExit) as error:  # an unroll the settings do not allow
        parser.error(str(error))
    print(f"[program_census] {args.task} --method {args.method}, {result['runs']} runs x {result['num_envs']} envs",
          flush=True)
    for name, program in result["programs"].items():
        print(f"[program_census]   {summary_line(name, program, result.get('backend'))}", flush=True)
    if args.compile:
        print(f"[program_census]   both: {result['instructions']:,} instructions compiled in {result['compile_s']:.1f}s",
              flush=True)
    os.makedirs(args.out, exist_ok=True)
    summary = {"runtime": settings, "args": vars(args), "result": result}
    with open(os.path.join(args.out, "program_census.json"), "w") as f:
        json.dump(summary, f, indent=2)
    return summary


if __name__ == "__main__":
    main()
