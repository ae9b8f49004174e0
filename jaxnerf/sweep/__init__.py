"""Ablation sweeps: a grid of jaxnerf training + evaluation runs, gathered into one table.

    python -m jaxnerf.sweep --flagfile=experiments/sweeps/smoke.flags
    python -m jaxnerf.sweep --base=experiments/blender_cpu.flags \\
        --data_dir=../shared/data/nerf_synthetic/lego --sweep_dir=runs/sweeps/lego_L \\
        --grid=num_freqs_xyz=5,10,15 --seeds=0,1,2 --set=max_steps=1000 --eval_max_images=8
    python -m jaxnerf.sweep --base=experiments/blender_paper.flags \\
        --scenes_dir=data/nerf_synthetic --sweep_dir=runs/sweeps/blender_paper

The runs are the product of the --grid axes (one Config field and its values each), the
--variant list (named sets of overrides, one axis) and the --seeds. Each run resolves to
a full Config: field defaults < --base flagfile < --set < its grid/variant values < its
seed. Every config is validated before anything trains. Without --base and --data_dir
the base is the demo preset on the built-in scene, as for `python -m jaxnerf.train`.

Scenes. --data_dir is one scene; --scenes=DIR1,DIR2,... and/or --scenes_dir=PARENT (its
subfolders) are several, the first axis ("scene", labelled by folder name): each scene
gets its own runs, named `scene=lego,...`. A folder that holds no scene of the runs'
--dataset (no transforms_train.json for blender, poses_bounds.npy for llff,
train/intrinsics.txt for deepvoxels) is reported once and skipped; the rest run.

Run folders. Each run lives in <sweep_dir>/<name>__<hash>, for example
`num_freqs_xyz=4,num_fine_samples=0,seed=1__3fa9c2d1`. The name shows the swept values;
the hash (8 hex digits of SHA-256) identifies the whole resolved config, so a changed
--base or --set gives new folders instead of reusing runs trained otherwise. The hash
covers every field that changes what is trained or measured and leaves out where files
are and how often they are logged or saved (NOT_HASHED). Of data_dir it keeps only the
folder's name ("lego"): the same sweep hashes the same on every machine whatever the path
to the data, and runs on two scenes never share a folder. Fields at their defaults are
left out too, so a jaxnerf version that adds fields keeps the runs' names; a run whose
saved config.json differs from its config anyway (a changed default) is reported, not
reused.

Each run runs as one subprocess, `python -m jaxnerf.train --flagfile=<run>/run.flags`
(run.flags lists every field of the resolved config, so the run can be repeated by hand),
which trains and then evaluates (--eval_at_end, --eval_max_images=N), its output in
train.log; the sweep times training up to the evaluation's first line. A run whose
training an earlier sweep finished is evaluated alone, `python -m jaxnerf.eval
--train_dir=<run> --max_images=N` (output in eval.log). Children get
JAX_COMPILATION_CACHE_DIR=<sweep_dir>/jax_cache unless it is set, so the runs of a
setting's seeds share their compiles, which on CPU are a good part of a short run.

Backends. --backend=local (the default) runs the children on this machine, --parallel
at a time (--cpus_per_run=N pins each to N free cores). --backend=ray runs each as a
task on a Ray cluster (--ray_address: host:port, auto, or local for a private one),
with --ray_cpus_per_run cores and --ray_gpus_per_run GPUs each; the run folders must be
on storage every node sees, which a probe on every node checks first. A run whose node
is lost starts again elsewhere (--ray_max_retries) from its checkpoint. Either way one
sweep works in a folder at a time (its lease, sweep.lock). docs/sweeps.md, "On a
cluster", says more.

Skipping and resuming. A run is finished when eval_test_<max_steps>/metrics.json exists
and sweep_run.json records that it was made with this --eval_max_images. Re-running the
same command skips finished runs, only evaluates runs whose training finished
(sweep_run.json records that too), and starts training again for the rest, which
jaxnerf.train resumes from the run's newest checkpoint. Ctrl-C or SIGTERM asks the
running trainers to save a checkpoint and stop. A lock file, inherited by the children,
keeps two sweeps (or a new sweep and the orphaned trainer of a `kill -9`-ed one) from
training one folder at once.

Reproducibility. Training randomness depends only on (seed, step), so on one machine the
same sweep gives identical metrics (steps, PSNR, SSIM), killed and resumed or not, in
sequence or with --parallel; only wall times and rays/s vary. Across machines the
metrics may differ in the last digits, growing with the steps: other jax/XLA versions
fuse and order floating-point reductions differently, CPU and GPU kernels differ, and the
number of CPU threads can change how XLA splits work. Compare numbers made by the same
software on the same kind of device.

Results: results.csv (one row per run), results_summary.csv (mean and sample std over
seeds per setting), results.md (both tables) and, with matplotlib, psnr_vs_<axis>.png.
Over several scenes, the tables have a "scene" column (per-scene rows) and
results_scene_mean.csv (and results.md) the mean over the scenes of each setting.
"""

# The modules, each importing only those before it: axes (the swept values), base (the
# base flagfile and scene), plan (runs, names, hashes), state (a run's files), locks (the
# sweep's lease, run locks, CPU slots), child (a child process and its log), runner (the
# Sweeper and the local backend), node, ray_attempts, ray_connect and ray_backend (the
# Ray backend: a task on its node, how an attempt went, joining or starting a cluster,
# the driver), results and report (the tables and plots), cli (the flags and main;
# __main__ runs it). paper_table and findings are the reports' own commands
# (`python -m jaxnerf.sweep.paper_table`). Import from the module that defines a name;
# this docstring is --help's usage.
