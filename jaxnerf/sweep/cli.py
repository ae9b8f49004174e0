"""The sweep's command line: its absl flags and main(), on top of the other modules.

`python -m jaxnerf.sweep` (__main__.py) defines the flags once and runs main(),
which plans the sweep, runs it and writes the results.
"""

from __future__ import annotations

import os
import shlex
import sys

from absl import flags, logging

from jaxnerf.errors import ConfigError
from jaxnerf.hosts import private_network as network
from jaxnerf.sweep.locks import SweepLease
from jaxnerf.sweep.plan import Plan, prepare
from jaxnerf.sweep.ray_backend import RayBackend, RayOptions, parse_resources
from jaxnerf.sweep.ray_connect import import_ray, require_private_network
from jaxnerf.sweep.report import write_results
from jaxnerf.sweep.runner import Sweeper
from jaxnerf.sweep.state import is_finished, write_json

# absl files a flag under the module that defines it, and --help lists only the main
# module's flags: disclaiming this module files the flags under define_flags' caller,
# __main__, so --help lists them.
flags.disclaim_key_flags()


def define_flags() -> None:
    """Defines the sweep's flags, filed under the calling module (call it once)."""
    flags.DEFINE_string(
        "base", "", "Flagfile of the runs' shared config (e.g. experiments/blender_cpu.flags)."
    )
    flags.DEFINE_multi_string(
        "grid", [], "A swept field and its values, e.g. num_freqs_xyz=0,4,10 (repeatable)."
    )
    flags.DEFINE_multi_string(
        "variant",
        [],
        "One point of the variant axis: [label:]field=value,field=value (repeatable; "
        "'' or 'label:' is the base).",
    )
    flags.DEFINE_multi_string(
        "set", [], "A config override for every run, e.g. max_steps=300 (repeatable)."
    )
    flags.DEFINE_string("seeds", "", "Seeds of each setting, e.g. 0,1,2 (empty: the base's).")
    flags.DEFINE_string("sweep_dir", "", "Folder for the runs and results (required).")
    flags.DEFINE_string("data_dir", "", "Scene folder (empty: --base's, else the built-in one).")
    flags.DEFINE_string(
        "scenes",
        "",
        "Several scene folders, DIR1,DIR2,...: each scene its own runs (instead of --data_dir).",
    )
    flags.DEFINE_string(
        "scenes_dir",
        "",
        "A folder whose subfolders are scenes (e.g. nerf_synthetic): each its own runs; "
        "subfolders that are no scene of the runs' --dataset are skipped.",
    )
    flags.DEFINE_integer("eval_max_images", 0, "Test images evaluated per run (0: all).")
    flags.DEFINE_integer("parallel", 1, "Runs at a time (each its own processes).")
    flags.DEFINE_integer(
        "cpus_per_run",
        0,
        "Local backend: pin each run to this many free cores (0: every run uses every "
        "core, as a plain jaxnerf.train does). The thread count changes a run's last bits.",
    )
    flags.DEFINE_bool("dry_run", False, "List the runs and their state, then exit.")
    flags.DEFINE_enum(
        "backend",
        "local",
        ["local", "ray"],
        "Where the runs' processes run: local (this machine, --parallel at a time) or "
        "ray (each a task on a Ray cluster; pip install -e '.[ray]').",
    )
    flags.DEFINE_string(
        "ray_address",
        "local",
        "--backend=ray: the cluster (host:port, or auto for the one `ray start` made "
        "here), or local: a private cluster on this machine for the sweep's lifetime, "
        "in a loopback-only network namespace (refused where none can be made).",
    )
    flags.DEFINE_float(
        "ray_cpus_per_run", 2, "--backend=ray: CPU cores of one run (its XLA threads)."
    )
    flags.DEFINE_float(
        "ray_gpus_per_run",
        -1,
        "--backend=ray: GPUs of one run; -1: one where the cluster has GPUs, else none.",
    )
    flags.DEFINE_integer(
        "ray_max_retries",
        3,
        "--backend=ray: times a run is started again (from its checkpoint) when Ray "
        "loses its node or worker process; a run that fails by itself is not retried.",
    )
    flags.DEFINE_string(
        "ray_resources",
        "",
        "--backend=ray: custom Ray resources of one run, NAME=AMOUNT,... (e.g. "
        "lego_data=1 for nodes started with --resources='{\"lego_data\": 4}').",
    )


def _ray_options(FLAGS) -> RayOptions:
    import_ray()  # Says how to install Ray before anything is planned.
    if FLAGS.ray_cpus_per_run < 1 or FLAGS.ray_cpus_per_run != int(FLAGS.ray_cpus_per_run):
        raise ConfigError(
            f"--ray_cpus_per_run must be a whole number >= 1, got {FLAGS.ray_cpus_per_run}."
        )
    if FLAGS.ray_gpus_per_run < 0 and FLAGS.ray_gpus_per_run != -1:
        raise ConfigError(f"--ray_gpus_per_run must be >= 0 or -1, got {FLAGS.ray_gpus_per_run}.")
    if FLAGS.ray_max_retries < 0:
        raise ConfigError(f"--ray_max_retries must be >= 0, got {FLAGS.ray_max_retries}.")
    return RayOptions(
        address=FLAGS.ray_address,
        cpus_per_run=int(FLAGS.ray_cpus_per_run),
        gpus_per_run=FLAGS.ray_gpus_per_run,
        max_retries=FLAGS.ray_max_retries,
        resources=parse_resources(FLAGS.ray_resources),
    )


def _run(
    plan: Plan, parallel: int, cpus_per_run: int, ray_options: RayOptions | None
) -> dict[str, str]:
    """Runs the plan on its backend; run name -> outcome."""
    if ray_options is None:
        return Sweeper(plan, parallel, cpus_per_run=cpus_per_run).run_all()
    backend = RayBackend(plan, ray_options)
    try:
        print(backend.connect(), flush=True)
        backend.check_storage()
        return Sweeper(plan, backend=backend).run_all()
    finally:
        backend.close()


def _enter_private_network() -> None:
    """--ray_address=local: this process executed again inside a loopback-only network
    namespace, before it does anything else (making one needs a single-threaded process,
    which a fresh interpreter is). Returns once inside, or once one was refused (the
    backend then says why)."""
    if network.loopback_only() or network.STATE_VARIABLE in os.environ:
        return
    main_module = sys.modules.get("__main__")
    spec = getattr(main_module, "__spec__", None)
    if spec is None or spec.name != "jaxnerf.sweep.__main__":
        raise ConfigError(
            "--ray_address=local starts its cluster in a network namespace of its own, "
            "for which the sweep executes itself again: run it as `python -m jaxnerf.sweep`."
        )
    sys.stdout.flush()
    network.private_exec(sys.orig_argv[1:])


def main(argv: list[str]) -> None:
    FLAGS = flags.FLAGS
    if not FLAGS["verbosity"].present:
        # Keep stdout for progress: matplotlib logs its font cache at INFO.
        logging.set_verbosity(logging.WARNING)
    if FLAGS.parallel < 1:
        raise ConfigError(f"--parallel must be >= 1, got {FLAGS.parallel}.")
    if FLAGS.cpus_per_run < 0:
        raise ConfigError(f"--cpus_per_run must be >= 0, got {FLAGS.cpus_per_run}.")
    if FLAGS.backend == "ray" and (FLAGS["parallel"].present or FLAGS.cpus_per_run):
        raise ConfigError(
            "--parallel and --cpus_per_run are the local backend's: on Ray, give each run "
            "--ray_cpus_per_run cores and the cluster runs as many as fit."
        )
    if FLAGS.backend == "ray" and FLAGS.ray_address == "local" and not FLAGS.dry_run:
        _enter_private_network()
        require_private_network()  # Refused before anything is planned or written.
    ray_options = _ray_options(FLAGS) if FLAGS.backend == "ray" else None
    plan = prepare(
        sweep_dir=FLAGS.sweep_dir,
        base=FLAGS.base,
        grid=FLAGS.grid,
        variants=FLAGS.variant,
        sets=FLAGS["set"].value,
        seeds=FLAGS.seeds,
        data_dir=FLAGS.data_dir,
        eval_max_images=FLAGS.eval_max_images,
        scenes=FLAGS.scenes,
        scenes_dir=FLAGS.scenes_dir,
    )
    command = shlex.join(["python", "-m", "jaxnerf.sweep", *sys.argv[1:]])
    for path, why in plan.skipped_scenes:
        print(f"Skipping scene {path}: {why}.", flush=True)
    where = plan.data_dir
    if plan.scenes:
        where = f"{len(plan.scenes)} scenes ({plan.description['scene']})"
    how = f"{FLAGS.parallel} at a time" if ray_options is None else "on a Ray cluster"
    print(f"Sweep of {len(plan.runs)} runs on {where} in {plan.sweep_dir} ({how})", flush=True)
    if FLAGS.dry_run:
        for i, run in enumerate(plan.runs, 1):
            state = "finished" if is_finished(run, plan.eval_max_images) else "to run"
            print(f"  {i}/{len(plan.runs)} {run.name}  [{state}]")
        return
    try:
        plan.sweep_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"Cannot create --sweep_dir {plan.sweep_dir} ({e}).") from None
    with SweepLease(plan.sweep_dir, FLAGS.backend):
        write_json(
            plan.sweep_dir / "sweep.json",
            {**plan.description, "command": command, "runs": [r.name for r in plan.runs]},
        )
        outcomes = _run(plan, FLAGS.parallel, FLAGS.cpus_per_run, ray_options)
    written, note = write_results(plan, command)
    counts = {o: list(outcomes.values()).count(o) for o in sorted(set(outcomes.values()))}
    print(
        "Sweep: "
        + ", ".join(f"{n} {o}" for o, n in counts.items())
        + f". Results: {', '.join(p.name for p in written)} in {plan.sweep_dir}"
    )
    if note:
        print(note)
    if {"interrupted", "not started"} & set(outcomes.values()):
        sys.exit(130)
    if {"failed", "busy"} & set(outcomes.values()):
        sys.exit(1)
