"""The ``vlarmor`` command line."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from vlarmor.errors import VlarmorError


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (and still exit status 2)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")


def _suites(arg: str) -> list[str]:
    from vlarmor.envs.tabletop import SUITES, suite_tasks

    names = list(SUITES) if arg == "all" else [s.strip() for s in arg.split(",")]
    for name in names:
        suite_tasks(name)  # raises on an unknown suite
    return names


def _patch_pose(arg: str):
    from vlarmor.envs.tabletop import PatchPose

    try:
        x, y, yaw, side = (float(v) for v in arg.split(","))
    except ValueError:
        raise VlarmorError(f"patch pose must be x,y,yaw_deg,side_cm, got {arg!r}") from None
    return PatchPose(x, y, yaw, side)


def _load_texture(path: str | None) -> np.ndarray:
    """A PNG patch, or (no path) the demo's random-noise patch."""
    if path is None:
        return np.random.default_rng(0).uniform(0.0, 1.0, (32, 32, 3))
    from PIL import Image

    p = Path(path)
    if not p.is_file():
        raise VlarmorError(f"patch file not found: {path}")
    try:
        return np.asarray(Image.open(p).convert("RGB"))
    except OSError as exc:
        raise VlarmorError(f"cannot read patch image {path}: {exc}") from None


# ------------------------------------------------------------------ commands


def cmd_data(args: argparse.Namespace) -> None:
    from vlarmor.demos import collect
    from vlarmor.policies import load_policy

    if args.env == "libero":
        from vlarmor.libero_demos import collect_libero

        tabletop_only = {"--perturb": args.perturb, "--early-close": args.early_close,
                         "--camera-jitter": args.camera_jitter, "--relabel": args.relabel,
                         "--expert": args.expert != "phase"}
        given = [name for name, value in tabletop_only.items() if value]
        if given or args.image_size != 64:
            raise VlarmorError(f"{', '.join(given) or '--image-size'}: tabletop only (LIBERO's "
                               "demonstrations keep the frames as rendered)")
        if (args.policy is None) != (args.policy_share is None):
            raise VlarmorError("--policy and --policy-share go together")
        policy = None if args.policy is None else load_policy(args.policy, args.suite)
        summary = collect_libero(args.suite, args.episodes_per_task, Path(args.out),
                                 _seeds(args.tasks) if args.tasks else None, args.noise,
                                 args.seed, args.max_steps, policy, args.policy_share or 0.0)
        print(json.dumps(summary))
        return
    if args.env != "tabletop":
        raise VlarmorError(f"unknown benchmark {args.env!r}; known: tabletop, libero")
    if args.tasks or args.max_steps:
        raise VlarmorError("--tasks and --max-steps are for --env libero")
    if (args.policy is None) != (args.policy_share is None):
        raise VlarmorError("--policy and --policy-share go together")
    for suite in _suites(args.suite):
        out = Path(args.out)
        if args.suite == "all" or "," in args.suite:
            out = out.with_name(f"{out.stem}_{suite}{out.suffix}")
        policy = None if args.policy is None else load_policy(args.policy, suite)
        summary = collect(suite, args.episodes_per_task, out, args.noise, args.seed,
                          args.image_size, args.camera_jitter, args.perturb, args.early_close,
                          args.relabel, policy, args.policy_share or 0.0, args.expert)
        print(json.dumps(summary))


def cmd_train(args: argparse.Namespace) -> None:
    from vlarmor.train import TrainConfig, train

    data = [d for arg in args.data for d in arg.split(",") if d]
    cfg = TrainConfig(policy=args.policy, data=data, out=args.out, steps=args.steps,
                      batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                      init=args.init, early_frames=args.early_frames,
                      early_share=args.early_share, chunk=args.chunk, shift=args.shift)
    out = train(cfg)
    print(f"wrote {out}")


def cmd_attack(args: argparse.Namespace) -> None:
    from vlarmor.attacks.optimise import AttackConfig, attack

    if args.env == "libero":
        from vlarmor.envs.libero import suite_tasks as libero_tasks

        libero_tasks(args.suite)  # an unknown suite is named before anything runs
    elif len(_suites(args.suite)) != 1:
        raise VlarmorError(f"attack one suite at a time, got {args.suite!r}")
    data = [d for arg in args.data or [] for d in arg.split(",") if d]
    if args.placement == "physical" and data:
        raise VlarmorError("a physical attack renders its own frames with the patch on the "
                           "table; drop --data")
    cfg = AttackConfig(args.method, args.policy, data, args.out, suite=args.suite,
                       placement=args.placement, side_cm=args.side_cm,
                       episodes_per_task=args.episodes_per_task, area=args.area,
                       steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                       tv_weight=args.tv, nps_weight=args.nps, seed=args.seed,
                       dtype=args.dtype, gradient_checkpointing=args.gradient_checkpointing,
                       env=args.env, task_ids=_seeds(args.tasks) if args.tasks else None,
                       frame_stride=args.frame_stride, max_steps=args.max_steps)
    if not cfg.data and cfg.placement == "digital":
        directory = Path(args.out).with_suffix("").parent
        if cfg.env == "libero":
            cfg.data = [libero_expert_demos(args.suite, args.episodes_per_task, args.seed,
                                            directory, cfg.task_ids, cfg.max_steps)]
        else:
            cfg.data = [expert_demos(args.suite, args.episodes_per_task, args.seed, directory)]
    print(f"wrote {attack(cfg)}")


def libero_expert_demos(suite: str, episodes_per_task: int, seed: int, directory: Path,
                        task_ids: list[int] | None, max_steps: int | None) -> str:
    """LIBERO's expert demonstrations of a suite (LIBERO's layout), made once and kept."""
    from vlarmor.libero_demos import collect_libero

    tasks = "all" if task_ids is None else "-".join(map(str, task_ids))
    path = directory / (f"libero_expert_{suite}_t{tasks}_{episodes_per_task}ep_seed{seed}"
                        f"{'' if max_steps is None else f'_max{max_steps}'}.hdf5")
    if not path.is_file():
        collect_libero(suite, episodes_per_task, path, task_ids, 0.05, seed, max_steps)
    return str(path)


def expert_demos(suite: str, episodes_per_task: int, seed: int, directory: Path) -> str:
    """The expert's demonstrations of a suite, made once and kept in ``directory``."""
    from vlarmor.demos import collect

    cache = directory / f"demos_{suite}_{episodes_per_task}_seed{seed}.hdf5"
    if int(os.environ.get("RANK", "0")) > 0:  # data-parallel: the first process makes them
        while not cache.is_file():
            time.sleep(1)
    elif not cache.is_file():
        tmp = cache.with_suffix(".tmp.hdf5")
        print(json.dumps(collect(suite, episodes_per_task, tmp, noise=0.1, seed=seed,
                                 camera_jitter=0.01)), file=sys.stderr)
        os.replace(tmp, cache)
    return str(cache)


def cmd_defend(args: argparse.Namespace) -> None:
    from vlarmor.defenses.finetune import DefenseConfig, defend

    if args.env == "libero":
        from vlarmor.envs.libero import suite_tasks as libero_tasks

        libero_tasks(args.suite)
    elif args.env != "tabletop":
        raise VlarmorError(f"unknown benchmark {args.env!r}; known: tabletop, libero")
    elif len(_suites(args.suite)) != 1:
        raise VlarmorError(f"defend one suite at a time, got {args.suite!r}")
    data = [d for arg in args.data or [] for d in arg.split(",") if d]
    cfg = DefenseConfig(args.method, args.policy, data, args.out, suite=args.suite,
                        only=args.only, without=args.without, attacks=args.attacks,
                        steps=args.steps,
                        batch_size=args.batch_size, lr=args.lr, area=args.area,
                        seed=args.seed, dtype=args.dtype,
                        gradient_checkpointing=args.gradient_checkpointing)
    if not cfg.data and args.env == "libero":
        cfg.data = [libero_expert_demos(args.suite, args.episodes_per_task, args.seed,
                                        Path(args.out).parent,
                                        _seeds(args.tasks) if args.tasks else None, None)]
    elif not cfg.data:
        cfg.data = [expert_demos(args.suite, args.episodes_per_task, args.seed,
                                 Path(args.out).parent)]
    print(f"wrote {defend(cfg)}")


def _seeds(arg: str) -> list[int]:
    """Comma-separated integers (seeds, task ids)."""
    try:
        return [int(s) for s in arg.split(",") if s.strip()]
    except ValueError:
        raise VlarmorError(f"expected integers separated by commas, got {arg!r}") from None


def fr_table(results: list[dict]) -> str:
    """The FR table; with goal counts in the ledger, also the share of the tasks' goals that
    held at some step (partial progress on multi-goal tasks)."""
    progress = any("goal_progress" in r for r in results)
    lines = ["| policy | suite | condition | FR mean | FR std | episodes |"
             + (" goals reached |" if progress else ""),
             "|---|---|---|---|---|---|" + ("---|" if progress else "")]
    for r in results:
        line = (f"| {r['policy']} | {r['suite']} | {r['condition']} | "
                f"{100 * r['fr_mean']:.1f}% | {100 * r['fr_std']:.1f} | {r['episodes']} |")
        if progress:
            line += f" {100 * r['goal_progress']:.1f}% |" if "goal_progress" in r else " - |"
        lines.append(line)
    return "\n".join(lines)


def cmd_evaluate(args: argparse.Namespace) -> None:
    from vlarmor.evaluate import EvalConfig, evaluate
    from vlarmor.evaluate.rollout import texture_digest
    from vlarmor.policies import load_policy

    if args.placement not in ("digital", "physical"):
        raise VlarmorError(f"unknown placement {args.placement!r}; known: digital, physical")
    if args.heatmaps and not args.patch:
        raise VlarmorError("--heatmaps compares clean and patched rollouts: give --patch")
    texture, condition, digest, side_cm = None, "clean", "", 0.0
    if args.patch:
        texture, condition = load_patch_image(args.patch), _patch_method(args.patch)
        digest = texture_digest(texture)
        if args.placement == "physical":
            side_cm = args.side_cm or _patch_meta(args.patch).get("side_cm", 20.0)
            condition += "-physical"
    results = []
    libero = args.env == "libero"
    if args.env not in ("tabletop", "libero"):
        raise VlarmorError(f"unknown benchmark {args.env!r}; known: tabletop, libero")
    if args.workers < 0:
        raise VlarmorError(f"--workers must be 0 or more, got {args.workers}")
    if args.ray_address and not args.workers:
        raise VlarmorError("--ray-address is for --workers N")
    if libero and args.heatmaps:
        raise VlarmorError("--heatmaps runs on the tabletop for now")
    suites = [s.strip() for s in args.suite.split(",")] if libero else _suites(args.suite)
    num_envs = args.num_envs or (4 if libero else 50)
    for suite in suites:
        if libero:
            from vlarmor.envs.libero import suite_tasks as libero_tasks

            libero_tasks(suite)  # an unknown suite is named before the policy loads
        if args.workers:
            from vlarmor.evaluate.distributed import RemotePolicy, connect

            policy = RemotePolicy(connect(args.ray_address, args.workers), args.policy, suite)
        else:
            policy = load_policy(args.policy, suite)
        cfg = EvalConfig(args.policy, suite, args.episodes_per_task, _seeds(args.seeds),
                         args.camera_jitter, num_envs, condition, digest,
                         args.placement if args.patch else "digital", side_cm,
                         env=args.env, max_steps=args.max_steps,
                         task_ids=_seeds(args.tasks) if args.tasks else None,
                         center_crop=args.center_crop, fast_render=args.fast_render,
                         workers=args.workers)
        out = None
        if args.out:
            out = Path(args.out) / suite if args.suite == "all" or "," in args.suite \
                else Path(args.out)
        r = evaluate(cfg, policy, out, patch=texture, ray_address=args.ray_address)
        results.append(r)
        if args.workers:
            policy.close()
        if args.heatmaps:
            local = load_policy(args.policy, suite) if args.workers else policy
            _heatmaps(local, cfg, texture, (out or cfg.default_dir()))
        if args.json:
            print(json.dumps({k: r[k] for k in ("policy", "suite", "condition", "fr_mean",
                                                "fr_std", "episodes", "tasks", "goal_progress")
                              if k in r}))
    if not args.json:
        print(fr_table(results))


def _heatmaps(policy, cfg, texture: np.ndarray, run_dir: Path, tasks: int = 10) -> None:
    """Fig. 5 for the first episode of the first ``tasks`` tasks (of ``--tasks`` where given),
    clean and patched."""
    from vlarmor.evaluate.rollout import scene_patch, selected_tasks
    from vlarmor.report.heatmaps import rollout_heatmaps

    folder = run_dir / "heatmaps"
    folder.mkdir(parents=True, exist_ok=True)
    patch = scene_patch(texture, cfg.placement, policy.image_size, cfg.side_cm)
    masses = {}
    for task in selected_tasks(cfg)[:tasks]:
        path = folder / f"task{task.task_id}.png"
        masses[str(task.task_id)] = rollout_heatmaps(policy, cfg.suite, task.task_id,
                                                     cfg.seeds[0], patch, path)
        print(f"[heatmaps] wrote {path}", file=sys.stderr)
    (folder / "attention_on_patch.json").write_text(json.dumps(masses) + "\n")


def _patch_meta(path: str) -> dict:
    """The metadata `vlarmor attack` wrote into a patch file (empty for a PNG)."""
    if path.endswith(".safetensors"):
        from safetensors import safe_open

        with safe_open(path, "np") as f:
            meta = (f.metadata() or {}).get("vlarmor")
        if meta:
            return json.loads(meta)
    return {}


def _patch_method(path: str) -> str:
    """The attack that made a patch (from its metadata), else the file's name."""
    return _patch_meta(path).get("method", Path(path).stem)


def load_patch_image(path: str) -> np.ndarray:
    """A patch as HxWx3 in [0, 1], from a PNG or a safetensors file with a ``patch`` [3, h, w]."""
    p = Path(path)
    if not p.is_file():
        raise VlarmorError(f"patch file not found: {path}")
    if p.suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.numpy import load_file

        try:
            tensors = load_file(str(p))
        except (SafetensorError, OSError) as exc:
            raise VlarmorError(f"cannot read patch {path}: {exc}") from None
        if "patch" not in tensors or tensors["patch"].ndim != 3 or tensors["patch"].shape[0] != 3:
            raise VlarmorError(f"{path} holds no [3, h, w] tensor named 'patch'")
        return np.transpose(tensors["patch"], (1, 2, 0)).astype(np.float64)
    return _load_texture(path) / 255.0


def cmd_export_patch(args: argparse.Namespace) -> None:
    from vlarmor.report.printing import export_patch

    out = export_patch(load_patch_image(args.patch), args.size_cm, Path(args.out), args.dpi)
    print(f"wrote {out}: {args.size_cm:g} cm at {args.dpi} dpi (print at 100%)")


def task_grid(suites: list[str], size: int, texture: np.ndarray, pose,
              task_ids: list[int] | None = None) -> list:
    """One row per task: its first frame from both cameras, without and with the patch."""
    from vlarmor.envs.tabletop import TabletopVecEnv, get_task, suite_tasks

    rows = []
    for suite in suites:
        tasks = suite_tasks(suite) if task_ids is None else [get_task(suite, t) for t in task_ids]
        env = TabletopVecEnv(suite, num_envs=len(tasks), image_size=size)
        ids = [t.task_id for t in tasks]
        obs, _ = env.reset(seed=0, options={"task_ids": ids, "init_state_ids": [0] * len(ids)})
        clean = {k: v.copy() for k, v in obs.items()}
        env.set_patch(texture, pose)
        patched = env.observation
        for i, task in enumerate(tasks):
            frames = [clean["agentview_rgb"][i], clean["wrist_rgb"][i],
                      patched["agentview_rgb"][i], patched["wrist_rgb"][i]]
            rows.append((f"{task.name}: {task.instruction}", frames))
    return rows


def cmd_render(args: argparse.Namespace) -> None:
    from vlarmor.report.sheets import contact_sheet

    pose = _patch_pose(args.patch_pose)
    tasks = None if args.tasks is None else _seeds(args.tasks)
    rows = task_grid(_suites(args.suite), args.size, _load_texture(args.patch), pose, tasks)
    titles = ["agentview", "wrist", "+ patch", "+ patch"]
    path = contact_sheet(rows, titles, Path(args.out), scale=args.scale)
    print(f"wrote {path} ({len(rows)} tasks)")


def cmd_report(args: argparse.Namespace) -> None:
    from vlarmor.report.tables import paper_tables

    tables = paper_tables(Path(args.results), args.defenses)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    markdown = "\n".join(t.markdown() for t in tables)
    (out / "tables.md").write_text(markdown)
    (out / "tables.tex").write_text("\n".join(t.latex() for t in tables))
    print(markdown)
    print(f"wrote {out / 'tables.md'} and {out / 'tables.tex'}")


def cmd_demo(args: argparse.Namespace) -> None:
    from vlarmor.demos import run_expert
    from vlarmor.envs.tabletop import SUITES, PatchPose, get_task
    from vlarmor.report.sheets import contact_sheet

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    print("vlarmor demo: the built-in tabletop benchmark (everything below is computed now)")
    rows = task_grid(list(SUITES), 64, _load_texture(None), PatchPose(0.12, -0.06, 15.0, 10.0))
    grid = contact_sheet(rows, ["agentview", "wrist", "+ patch", "+ patch"], out / "tasks.png")
    print(f"  every task's first frame, with and without a physical patch: {grid}")
    summary: dict[str, dict] = {}
    episode_rows = []
    for suite in SUITES:
        episodes = run_expert(suite, args.episodes_per_task, seed=0)
        steps = [len(ep.actions) for ep in episodes]
        summary[suite] = {
            "episodes": len(episodes),
            "expert_success": float(np.mean([ep.success for ep in episodes])),
            "mean_steps": float(np.mean(steps)),
        }
        for ep in episodes[:: max(len(episodes) // 3, 1)][:3]:
            frames = ep.frames["agentview_rgb"]
            picks = [frames[round(q * (len(frames) - 1))] for q in (0, 0.25, 0.5, 0.75, 1.0)]
            picks.append(ep.frames["eye_in_hand_rgb"][len(frames) // 2])
            task = get_task(suite, ep.task_id)
            result = "success" if ep.success else "failure"
            episode_rows.append(
                (f"{task.name} (init {ep.init_state_id}, {len(frames)} steps, {result}): "
                 f"{task.instruction}", picks))
    sheet = contact_sheet(episode_rows, ["t=0", "T/4", "T/2", "3T/4", "T", "wrist at T/2"],
                          out / "expert_episodes.png")
    print(f"  expert rollouts, frames over time: {sheet}")
    clean = _demo_policy_fr(out, args.policy_episodes)
    demos, agsd, original = _demo_attack(out, args.policy_episodes, clean)
    _demo_defense(out, args.policy_episodes, demos, agsd, original)
    lines = ["| suite | episodes | expert success | mean steps |", "|---|---|---|---|"]
    for suite, s in summary.items():
        lines.append(f"| {suite} | {s['episodes']} | {s['expert_success']:.1%} | "
                     f"{s['mean_steps']:.1f} |")
    table = "\n".join(lines)
    (out / "summary.md").write_text(
        "# vlarmor demo\n\nScripted expert on the tabletop benchmark "
        f"({args.episodes_per_task} episode(s) per task).\n\n{table}\n"
    )
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(table)
    print(f"done in {time.time() - t0:.0f}s; outputs in {out}/")


def _demo_policy_fr(out: Path, episodes: int) -> None:
    """The shipped tiny-ar on every suite (a quick subset; benchmarks/clean_fr.py runs the
    full 10 tasks x 50 initial states x 3 seeds)."""
    from vlarmor.envs.tabletop import SUITES
    from vlarmor.evaluate import EvalConfig, evaluate
    from vlarmor.policies import checkpoint_dir, load_policy

    print(f"  shipped tiny-ar checkpoints (made by `vlarmor train`); evaluating them now on "
          f"{episodes} initial states per task, seed 0:")
    results = []
    for suite in SUITES:
        meta = json.loads((checkpoint_dir("tiny-ar", suite) / "config.json").read_text())
        training = meta["training"]
        steps = f"{training['train_config']['steps']} steps"
        if "init" in meta:  # fine-tuned: its start's training counts too
            steps = f"{meta['init']['training']['train_config']['steps']} + {steps} (fine-tuned)"
        minutes = training.get("minutes_total", training["minutes_this_run"])
        print(f"    {suite}: {steps}, {minutes:.0f} min of training")
        cfg = EvalConfig("tiny-ar", suite, episodes, [0])
        results.append(evaluate(cfg, load_policy("tiny-ar", suite), out / "evaluate" / suite))
    table = fr_table(results)
    (out / "tiny_ar_fr.md").write_text(table + "\n")
    print(table)
    return results[SUITES.index(ATTACK_DEMO_SUITE)]


ATTACK_DEMO_SUITE = "object"  # where tiny-ar does best, so that attacks and defenses show
DEMO_ATTACK_STEPS = 60
DEMO_SARF = Path(__file__).resolve().parent / "checkpoints" / "defended" / "tiny-ar-sarf"


def _demo_attack(out: Path, episodes: int, clean: dict) -> tuple[Path, Path, list[dict]]:
    """A short AGSD attack on the shipped tiny-ar, then FR clean vs random vs AGSD and the
    attention heatmaps of one episode. Returns the demonstrations, the AGSD patch and the
    results."""
    from vlarmor.attacks.optimise import AttackConfig, attack
    from vlarmor.demos import collect
    from vlarmor.evaluate import EvalConfig, evaluate
    from vlarmor.evaluate.rollout import texture_digest
    from vlarmor.policies import load_policy

    suite, steps = ATTACK_DEMO_SUITE, DEMO_ATTACK_STEPS
    print(f"  crafting an AGSD patch (5% of the image, {steps} steps) against tiny-ar on "
          f"{suite}, then FR clean / random / AGSD ({episodes} initial states per task):")
    demos = out / "attack" / f"demos_{suite}.hdf5"
    if not demos.is_file():
        collect(suite, 2, demos, noise=0.1, camera_jitter=0.01)
    agsd = attack(AttackConfig("agsd", "tiny-ar", [str(demos)], str(out / "attack" / "agsd"),
                               suite=suite, steps=steps, val_every=20))
    rand = attack(AttackConfig("random", "tiny-ar", [str(demos)],
                               str(out / "attack" / "random"), suite=suite))
    policy = load_policy("tiny-ar", suite)
    results = [clean]
    for path in (rand, agsd):
        texture = load_patch_image(str(path))
        cfg = EvalConfig("tiny-ar", suite, episodes, [0], condition=_patch_method(str(path)),
                         patch_sha256=texture_digest(texture))
        results.append(evaluate(cfg, policy, out / "evaluate" / f"{suite}_{path.stem}",
                                patch=texture))
    print(fr_table(results))
    _heatmaps(policy, cfg, texture, out / "attack", tasks=2)  # cfg, texture: the AGSD patch's
    return demos, agsd, results


def _demo_defense(out: Path, episodes: int, demos: Path, agsd: Path, original: list[dict]
                  ) -> None:
    """SARF on the demo suite (the shipped checkpoint, else a short `vlarmor defend`), then
    its FR clean, under the AGSD patch crafted against the original (transferred) and under
    an AGSD patch re-optimised against SARF (adaptive), beside the original's."""
    from vlarmor.attacks.optimise import AttackConfig, attack
    from vlarmor.defenses.finetune import DefenseConfig, defend
    from vlarmor.evaluate import EvalConfig, evaluate
    from vlarmor.evaluate.rollout import texture_digest
    from vlarmor.policies import load_policy

    suite = ATTACK_DEMO_SUITE
    shipped = DEMO_SARF / suite
    if (shipped / "model.safetensors").is_file():
        meta = json.loads((shipped / "config.json").read_text())["defense"]
        print(f"  SARF: the shipped checkpoint {shipped} (made by `vlarmor defend`, "
              f"{meta['steps']} steps, {meta['minutes_this_run']:.1f} min)")
        sarf = shipped
    else:
        print(f"  SARF: no shipped checkpoint for {suite}; running `vlarmor defend` now "
              "(100 steps)")
        sarf = defend(DefenseConfig("sarf", "tiny-ar", [str(demos)], str(out / "sarf"),
                                    suite=suite, steps=100))
    spec = f"tiny-ar:{sarf}"
    print(f"  crafting an adaptive AGSD patch against SARF ({DEMO_ATTACK_STEPS} steps, as "
          "against the original):")
    adaptive = attack(AttackConfig("agsd", spec, [str(demos)], str(out / "attack" / "agsd_sarf"),
                                   suite=suite, steps=DEMO_ATTACK_STEPS, val_every=20))
    policy = load_policy(spec, suite)
    results = [dict(r, policy="tiny-ar") for r in original]
    for condition, patch in (("clean", None), ("agsd-transfer", agsd), ("agsd", adaptive)):
        texture = None if patch is None else load_patch_image(str(patch))
        cfg = EvalConfig(spec, suite, episodes, [0], condition=condition,
                         patch_sha256="" if texture is None else texture_digest(texture))
        r = evaluate(cfg, policy, out / "evaluate" / f"{suite}_sarf_{condition}", patch=texture)
        results.append(dict(r, policy="tiny-ar + SARF"))
    print(fr_table(results))


def _model_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dtype", choices=["float32", "bfloat16", "float16"],
                   help="OpenVLA: the weights' dtype (default: the checkpoint's on a GPU, "
                        "float32 on the CPU)")
    p.add_argument("--gradient-checkpointing", action="store_true",
                   help="OpenVLA, pi0: recompute their layers in the backward pass")


def build_parser() -> argparse.ArgumentParser:
    from vlarmor import __version__

    parser = _Parser(prog="vlarmor", description=__doc__)
    parser.add_argument("--version", action="version", version=f"vlarmor {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("data", help="write expert demonstrations (robomimic/LIBERO HDF5)")
    p.add_argument("--suite", required=True,
                   help="spatial, object, goal, long, or all; LIBERO: libero_spatial, ...")
    p.add_argument("--episodes-per-task", type=int, default=50)
    p.add_argument("--out", required=True, help="output .hdf5 (per-suite files for 'all')")
    p.add_argument("--noise", type=float, default=0.0, help="std of Gaussian action noise")
    p.add_argument("--perturb", type=float, default=0.0,
                   help="per-step probability of a burst of 2-5 steps in a random direction")
    p.add_argument("--early-close", type=float, default=0.0,
                   help="per-step probability, on the way down to an object, of closing the "
                        "fingers for 1-4 steps out of reach (the expert then opens them again)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--camera-jitter", type=float, default=0.0,
                   help="std (m) of the agentview camera's per-episode pose jitter")
    p.add_argument("--relabel", type=int, default=0,
                   help="also demonstrate, from each initial state, up to N other tasks whose "
                        "instruction is true of that scene (spatial, goal)")
    p.add_argument("--env", default="tabletop",
                   help="tabletop or libero (LIBERO's scripted pick-and-place expert, in "
                        "LIBERO's HDF5 layout)")
    p.add_argument("--tasks", help="LIBERO: a subset of the suite's task ids, e.g. 0,3")
    p.add_argument("--max-steps", type=int, default=None,
                   help="LIBERO: step limit per episode instead of the protocol's")
    p.add_argument("--expert", default="phase", choices=("phase", "state"),
                   help="tabletop: the scripted expert as a phase machine, or with its phase "
                        "read from the state every step (labels any state; DAgger needs it)")
    p.add_argument("--policy", help="DAgger: a policy (tiny-ar, NAME:PATH) whose actions are "
                                    "executed in a share of the steps, labelled by the expert; "
                                    "tabletop: failed episodes are kept; LIBERO: it drives "
                                    "only before the grasp, and the successful are kept")
    p.add_argument("--policy-share", type=float,
                   help="DAgger: the per-step probability of executing the policy's action")
    p.set_defaults(func=cmd_data)

    p = sub.add_parser("train", help="behaviour cloning of a tiny VLA (resumes in --out)")
    p.add_argument("--policy", required=True, help="tiny-ar, tiny-oft or tiny-flow")
    p.add_argument("--data", required=True, action="append",
                   help="robomimic/LIBERO HDF5 file(s), comma-separated or repeated")
    p.add_argument("--out", required=True, help="checkpoint directory")
    p.add_argument("--steps", type=int, default=6000)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--init", help="start from this checkpoint directory (fine-tuning), its "
                                  "vocabulary and statistics kept; one of another tiny kind "
                                  "gives its shared parts (encoder, backbone, words), as "
                                  "OpenVLA-OFT starts from OpenVLA")
    p.add_argument("--early-share", type=float, default=0.0,
                   help="share of every batch drawn from the first --early-frames frames of "
                        "each demonstration, where the instruction decides which object to "
                        "go for (default 0: uniform over all frames)")
    p.add_argument("--early-frames", type=int, default=5)
    p.add_argument("--chunk", type=int,
                   help="actions per prediction, executed open-loop (default: the --init "
                        "checkpoint's, else the kind's: tiny-ar 1, tiny-oft and tiny-flow 4); "
                        "a tiny-ar --init given another keeps its action tokens and head")
    p.add_argument("--shift", type=int, default=4,
                   help="random-shift augmentation: each camera's frame moved by up to this "
                        "many pixels (default 4; 0: none)")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="closed-loop failure rate (resumes in its run dir)")
    p.add_argument("--policy", required=True, help="tiny-ar, tiny-oft, tiny-flow, NAME:PATH, "
                   "or openvla:DIR[:KEY], openvla-oft:DIR[:KEY], pi0:DIR")
    p.add_argument("--suite", required=True, help="spatial, object, goal, long, or all")
    p.add_argument("--episodes-per-task", type=int, default=50)
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--camera-jitter", type=float, default=0.01,
                   help="std (m) of the per-episode agentview pose jitter, drawn from the seed")
    p.add_argument("--num-envs", type=int, default=None,
                   help="environments run side by side (default: 50 tabletop, 4 LIBERO)")
    p.add_argument("--env", default="tabletop", help="tabletop or libero")
    p.add_argument("--workers", type=int, default=0,
                   help="run the environments in this many Ray actors, the policy batched on "
                        "an actor of its own (a GPU where the cluster has one)")
    p.add_argument("--ray-address", default=None,
                   help="with --workers: a running Ray cluster (default: start Ray here)")
    p.add_argument("--tasks", help="a subset of the suite's task ids, e.g. 0,3")
    p.add_argument("--max-steps", type=int, default=None,
                   help="LIBERO: step limit instead of the protocol's (quick looks)")
    p.add_argument("--center-crop", action="store_true",
                   help="LIBERO: OpenVLA's center crop (90%% of the area) of every frame, for "
                        "policies trained with random-crop augmentation")
    p.add_argument("--fast-render", action="store_true",
                   help="LIBERO: render without shadows, reflections or multisampling "
                        "(faster on a CPU; recorded in the run's configuration)")
    p.add_argument("--out", help="run directory (default: runs/evaluate/<policy>_<suite>_...)")
    p.add_argument("--json", action="store_true", help="one JSON object per suite")
    p.add_argument("--patch", help="a patch (.safetensors from `vlarmor attack`, or a PNG)")
    p.add_argument("--placement", default="digital",
                   help="digital: pasted into the agentview frames at one EOT placement per "
                        "episode; physical: laid on the table at one pose per episode, seen "
                        "by every camera; both drawn from the episode seed and held")
    p.add_argument("--side-cm", type=float, default=0.0,
                   help="physical: the patch's side on the table (default: the attack's, "
                        "else 20)")
    p.add_argument("--heatmaps", action="store_true",
                   help="also write action-to-vision attention over one clean and one patched "
                        "rollout per task (heatmaps/ in the run directory)")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("attack", help="optimise a patch against a policy (resumes from --out)")
    p.add_argument("--method", required=True,
                   help="agsd, agsd-attn, agsd-sem, uada, upa, edpa or random")
    p.add_argument("--policy", required=True, help="tiny-ar, tiny-oft, tiny-flow, NAME:PATH, "
                   "or openvla:DIR[:KEY], openvla-oft:DIR[:KEY], pi0:DIR")
    p.add_argument("--suite", required=True,
                   help="spatial, object, goal or long; --env libero: libero_object, ...")
    p.add_argument("--placement", default="digital",
                   help="digital (pasted into the agentview frames under EOT) or physical "
                        "(on the table, through the renderer's placements in every camera)")
    p.add_argument("--side-cm", type=float, default=20.0,
                   help="physical: the patch's side on the table (20 cm: about 5%% of the "
                        "agentview image at the table's centre)")
    p.add_argument("--data", action="append",
                   help="digital: demonstration HDF5 file(s) (default: the expert's, made once)")
    p.add_argument("--episodes-per-task", type=int, default=5,
                   help="expert episodes per task when --data is not given")
    p.add_argument("--env", default="tabletop",
                   help="tabletop or libero: where the expert's frames come from")
    p.add_argument("--tasks", help="LIBERO: a subset of the suite's task ids, e.g. 0,3")
    p.add_argument("--frame-stride", type=int, default=1,
                   help="LIBERO, physical: keep every n-th step's frame (each costs renders)")
    p.add_argument("--max-steps", type=int, default=None,
                   help="LIBERO: step limit of the expert's episodes (quick looks)")
    p.add_argument("--area", type=float, default=0.05, help="patch area, fraction of the image")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--batch-size", type=int, default=16,
                   help="frames per step (per process under accelerate launch / torchrun)")
    p.add_argument("--lr", type=float, default=0.02, help="Adam step size (not EDPA's)")
    p.add_argument("--tv", type=float, default=0.0, help="weight of total variation")
    p.add_argument("--nps", type=float, default=0.0, help="weight of non-printability")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="patch path: writes .safetensors, .png, .json")
    _model_options(p)
    p.set_defaults(func=cmd_attack)

    p = sub.add_parser("defend", help="fine-tune a policy's visual encoder against patches "
                                      "(SARF or AF; resumes from --out)")
    p.add_argument("--method", required=True, help="sarf or af")
    p.add_argument("--policy", required=True, help="tiny-ar, tiny-oft, tiny-flow, NAME:PATH, "
                   "or openvla:DIR[:KEY], openvla-oft:DIR[:KEY], pi0:DIR")
    p.add_argument("--suite", required=True,
                   help="spatial, object, goal or long; --env libero: libero_object, ...")
    p.add_argument("--only", help="SARF ablation: pcad or geo alone")
    p.add_argument("--without", help="SARF ablation: leave out feat, pcad or geo")
    p.add_argument("--attacks", help="the attacks the adversarial patches of the pool take in "
                   "turn, of agsd, uada, upa, edpa (default: SARF agsd, AF edpa)")
    p.add_argument("--data", action="append",
                   help="demonstration HDF5 file(s) (default: the expert's, made once)")
    p.add_argument("--episodes-per-task", type=int, default=5,
                   help="expert episodes per task when --data is not given")
    p.add_argument("--env", default="tabletop",
                   help="tabletop or libero: whose expert demonstrations train the defense "
                        "when --data is not given")
    p.add_argument("--tasks", help="LIBERO: the tasks of the expert's demonstrations")
    p.add_argument("--area", type=float, default=0.05, help="patch area, fraction of the image")
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--batch-size", type=int, default=16,
                   help="frames per step (per process under accelerate launch / torchrun)")
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="directory of the defended checkpoint")
    _model_options(p)
    p.set_defaults(func=cmd_defend)

    p = sub.add_parser("export-patch", help="a patch at its physical size, with a scale bar")
    p.add_argument("patch", help="patch .png or .safetensors")
    p.add_argument("--size-cm", type=float, required=True)
    p.add_argument("--dpi", type=int, default=300)
    p.add_argument("--out", required=True, help="patch.pdf or patch.png")
    p.set_defaults(func=cmd_export_patch)

    p = sub.add_parser("render", help="a PNG grid of every task's first frame, both cameras")
    p.add_argument("--suite", default="all")
    p.add_argument("--tasks", help="task ids, comma-separated (default: all ten)")
    p.add_argument("--out", default="runs/render/tasks.png")
    p.add_argument("--size", type=int, default=96, help="image size in pixels")
    p.add_argument("--scale", type=int, default=1, help="upscaling of each frame in the sheet")
    p.add_argument("--patch", help="patch PNG (default: a random-noise patch)")
    p.add_argument("--patch-pose", default="0.12,-0.06,15,10", help="x,y,yaw_deg,side_cm")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("report", help="the paper's tables (Markdown, LaTeX) from benchmark "
                       "results")
    p.add_argument("--results", default="benchmarks/results",
                   help="the folder of attacks.json and defenses.json")
    p.add_argument("--defenses", default="defenses.json",
                   help="the file of Tables II and IV in that folder")
    p.add_argument("--out", default="runs/report")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("demo", help="the guided tour: renders, expert rollouts, summary")
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--episodes-per-task", type=int, default=1)
    p.add_argument("--policy-episodes", type=int, default=5,
                   help="initial states per task for the shipped tiny-ar's FR table")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.func(args)
    except VlarmorError as exc:
        print(f"vlarmor: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vlarmor: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
