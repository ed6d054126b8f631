"""Table 1 and the curves from run directories: ``python -m trvae_jax.report RUN_DIRS... --out docs/results.md``.

Each run directory (one per ``train.py`` call, any number of seeds) is reduced to one compact
summary per seed, ``docs/results/<cell>/<method>-seed<k>.json`` (the curve down-sampled to at
most 200 points, the final numbers, the config, the commit and the card; a few KB, never a
checkpoint). The report is rebuilt from those files alone, so it needs no run directory:
``python -m trvae_jax.report --out docs/results.md`` re-renders what is committed.

A cell is task-action-agents (``flock-PID-n4``); a method is the variant, plus every config
field that differs from the paper preset (``truestate[env.reset_controller=True]``). The final
return is the mean over the last 10 % of training (spec §9) of the training-episode return and
of the deterministic evaluation; the table gives mean +- std over seeds beside the paper's.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import math
import os
import sys

import numpy as np

from trvae_jax import config as config_lib

# Paper Table 1 (mean, std over 5 seeds) where transcribed; None: not transcribed yet.
PAPER = {
    "flock-PID-n4": {"truestate": (-22.90, 0.96), "ma2cl": (-52.71, 10.00), "trvae": (-13.7, None),
                     "pixels": (-55.0, None)},
}
# Config fields that never make a method different (bookkeeping, budget, seeds, sizes of logs).
# ``seeds_learner`` and ``flat_optimizer`` change how an update is computed, not what it is.
_IGNORED = ("seed", "num_seeds", "total_steps", "preset", "memory_budget_gb", "devices", "device_mode", "seeds_learner",
            "flat_optimizer", "log.", "task", "agents", "action", "variant")
# The physics that method names are relative to: MuJoCo MJX's contacts, what the rows before
# training's switch to the closed form (config.TrainConfig.env) ran on. Fixed, so that a row's name
# never changes with a default: a run on the closed form is ``...[env.backend=jax_contacts,...]``.
NAMING_PHYSICS = {"env.backend": "mjx"}
MAX_POINTS = 200
FINAL_FRACTION = 0.1


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = list(v) if isinstance(v, tuple) else v
    return out


def settings(cfg: config_lib.TrainConfig) -> list[str]:
    """Every setting of ``cfg`` that differs from the paper preset's, as ``name=value``. A budget
    other than the paper's for the task is a setting too (``total_steps=N``): a longer or shorter
    schedule is another experiment, whose seeds must neither join nor replace the paper-budget row.
    (A run stopped before its budget keeps its settings; the report marks it incomplete.)"""
    paper_cfg = config_lib.make_config("paper", variant=cfg.variant, task=cfg.task_name, agents=cfg.agents,
                                       action=cfg.action)
    paper = {**_flat(config_lib.to_dict(paper_cfg)), **NAMING_PHYSICS}
    ours = _flat(config_lib.to_dict(cfg))
    diff = [f"{k}={ours[k]}" for k in sorted(ours) if not k.startswith(_IGNORED) and ours[k] != paper.get(k)]
    if cfg.budget != paper_cfg.budget:
        diff.append(f"total_steps={cfg.budget}")
    return diff


def method_name(cfg: config_lib.TrainConfig) -> str:
    """The variant and its ``settings``: ``truestate[env.reset_controller=True]``."""
    diff = settings(cfg)
    return cfg.variant + (f"[{','.join(diff)}]" if diff else "")


def cell_name(cfg: config_lib.TrainConfig) -> str:
    return f"{cfg.task_name}-{cfg.action.upper()}-n{cfg.agents}"


def _downsample(x: np.ndarray, y: np.ndarray) -> tuple[list, list]:
    keep = np.isfinite(y)
    x, y = x[keep], y[keep]
    if len(x) > MAX_POINTS:
        idx = np.unique(np.linspace(0, len(x) - 1, MAX_POINTS).round().astype(int))
        x, y = x[idx], y[idx]
    return x.astype(int).tolist(), [round(float(v), 4) for v in y]


def _final(x: np.ndarray, y: np.ndarray, end: int) -> float:
    """Mean of the finite y over the last FINAL_FRACTION of training (x >= (1 - f) end)."""
    sel = (x >= (1.0 - FINAL_FRACTION) * end) & np.isfinite(y)
    return float(np.mean(y[sel])) if sel.any() else float("nan")


def summarize_run(run_dir: str) -> list[dict]:
    """One summary per seed of a run directory (config.json + metrics.jsonl)."""
    try:
        with open(os.path.join(run_dir, "config.json")) as f:
            meta = json.load(f)
        rows = [json.loads(line) for line in open(os.path.join(run_dir, "metrics.jsonl")) if line.strip()]
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"error: {run_dir} is not a readable run directory: {e}") from None
    cfg = config_lib.from_dict(meta["config"])
    train = [r for r in rows if "train/episode_return_seeds" in r]
    evals = [r for r in rows if "eval/return_seeds" in r]
    if not train:
        raise SystemExit(f"error: {run_dir}/metrics.jsonl has no training rows")
    steps = np.array([r["env_steps"] for r in train])
    end = int(steps[-1])
    ret = np.array([[np.nan if v is None else v for v in r["train/episode_return_seeds"]] for r in train], float)
    ev_steps = np.array([r["env_steps"] for r in evals])
    ev = (np.array([r["eval/return_seeds"] for r in evals], float).reshape(len(evals), -1) if evals
          else np.zeros((0, cfg.num_seeds)))  # a run with log.eval_every = 0 has no evaluations
    # each drone's evaluation return (logged since 82c4fa9; leader first): [evals, seeds, N]
    by_agent = [r for r in evals if "eval/agent_return_seeds" in r]
    ag_steps = np.array([r["env_steps"] for r in by_agent])
    ag = np.array([r["eval/agent_return_seeds"] for r in by_agent], float) if by_agent else None
    wall = np.array([r.get("wall_s", np.nan) for r in train], float)
    post = np.array([r.get("train/posterior_loss", np.nan) for r in train], float)
    # A run resumed on other trees or cards lists each (config.json's segments, in order).
    segs = meta.get("segments") or [{"versions": meta.get("versions", {})}]
    commit = "+".join(dict.fromkeys(str(g["versions"].get("git"))[:7] for g in segs if g["versions"].get("git"))) or None
    card = " + ".join(dict.fromkeys(g["versions"]["device"] for g in segs if g["versions"].get("device"))) or None
    # every process's chunk compile (recorded since d5ddded); None where a segment has none recorded
    compiles = [g.get("compile_s") for g in segs]
    compile_s = round(float(sum(compiles)), 2) if None not in compiles else None
    out = []
    for k in range(cfg.num_seeds):
        s = {
            "cell": cell_name(cfg), "method": method_name(cfg), "variant": cfg.variant, "seed": cfg.seed + k,
            "env_steps": end, "budget": cfg.budget, "complete": end >= cfg.budget,
            "final_train_return": _final(steps, ret[:, k], end),
            "final_eval_return": _final(ev_steps, ev[:, k], end) if len(evals) else float("nan"),
            "train_s": float(np.nanmax(wall)) if np.isfinite(wall).any() else None, "compile_s": compile_s,
            "curve": dict(zip(("env_steps", "train_return"), _downsample(steps, ret[:, k]))),
            "eval_curve": dict(zip(("env_steps", "eval_return"), _downsample(ev_steps, ev[:, k]))) if len(evals) else {},
            "wall_curve": dict(zip(("wall_s", "train_return"), _downsample(wall, ret[:, k]))),
            "commit": commit, "card": card,
            "config": meta["config"], "run_dir": os.path.basename(os.path.normpath(run_dir)),
        }
        if ag is not None:  # the leader's and each follower's share of the final evaluation return
            s["final_eval_agent_returns"] = [_final(ag_steps, ag[:, k, i], end) for i in range(ag.shape[2])]
        if np.isfinite(post).any():  # mean over seeds (the logged posterior loss is a seed mean)
            s["posterior_curve"] = dict(zip(("env_steps", "posterior_loss"), _downsample(steps, post)))
        out.append(s)
    return out


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_.=," else "_" for c in name)


def _origin(s: dict) -> tuple:
    """Where a seed's run began: its first commit and card (a resumed run appends later ones)."""
    first = lambda v, sep: v.split(sep)[0] if v else None  # noqa: E731
    return first(s.get("commit"), "+"), first(s.get("card"), " + ")


def write_summaries(summaries: list[dict], root: str, replace: bool = False) -> list[str]:
    """Write each seed's summary to ``root/CELL/METHOD-seedK.json``. A summary of the same run
    (the same first commit and card: the run resumed or summarised again) replaces the old one; one
    of another run of that cell, method and seed (a rerun) only with ``replace``, so that a rerun
    never overwrites a row's seed unasked. Checks every file before writing any."""
    paths = [os.path.join(root, s["cell"], f"{_safe(s['method'])}-seed{s['seed']}.json") for s in summaries]
    clashes = []
    for s, path in zip(summaries, paths):
        if os.path.exists(path) and not replace:
            with open(path) as f:
                old = json.load(f)
            if None not in _origin(old) + _origin(s) and _origin(old) != _origin(s):
                clashes.append(f"{path} holds seed {old['seed']} of a run begun at {' on '.join(_origin(old))} "
                               f"(run dir {old.get('run_dir')}); this one began at {' on '.join(_origin(s))}")
    if clashes:
        raise SystemExit("error: another run's summary is in place:\n  " + "\n  ".join(clashes)
                         + "\npass --replace to replace it (or add the run under another method or seed)")
    for s, path in zip(summaries, paths):
        os.makedirs(os.path.dirname(path), exist_ok=True)
        if os.path.exists(path):
            print(f"replacing {path}")
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(s, f, indent=None, separators=(",", ":"))
        os.replace(tmp, path)
    return paths


def load_summaries(root: str) -> list[dict]:
    return [json.load(open(p)) for p in sorted(glob.glob(os.path.join(root, "*", "*.json")))]


def _finite(values) -> list[float]:
    """The values that are numbers (a summary holds None or NaN where a run logged no finite return)."""
    return [float(v) for v in values if v is not None and math.isfinite(v)]


def _ms(x: list[float]) -> str:
    x = np.asarray(_finite(x), float)
    if not len(x):
        return "n/a"
    return f"{x.mean():.2f} ± {x.std():.2f}" if len(x) > 1 else f"{x[0]:.2f}"


def _paper_text(paper: tuple | None) -> str:
    """A ``PAPER`` entry as the tables print it: mean ± std, the mean alone, or "not transcribed"."""
    if paper is None:
        return "not transcribed"
    return f"{paper[0]:.2f} ± {paper[1]:.2f}" if paper[1] else f"{paper[0]:.2f}"


def render(summaries: list[dict]) -> str:
    """Markdown: one table row per (cell, method) with ours beside the paper's."""
    lines = ["| cell | method | seeds | env steps | training-episode return (last 10 %) | deterministic eval "
             "(last 10 %) | paper | distance (paper stds) | commit, card |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |"]
    groups: dict = {}
    for s in summaries:
        groups.setdefault((s["cell"], s["method"]), []).append(s)
    for (cell, method), ss in sorted(groups.items()):
        tr = [s["final_train_return"] for s in ss]
        ev = [s["final_eval_return"] for s in ss]
        paper = PAPER.get(cell, {}).get(ss[0]["variant"])  # the paper's method, whatever our options
        paper_txt = _paper_text(paper)
        dist = "n/a"
        if paper and paper[1]:
            parts = []
            for name, vals in (("train", tr), ("eval", ev)):
                vals = _finite(vals)
                if vals:
                    parts.append(f"{(np.mean(vals) - paper[0]) / paper[1]:+.1f} {name}")
            dist = ", ".join(parts) or "n/a"
        steps = sorted({s["env_steps"] for s in ss})
        budget = ss[0]["budget"]
        steps_txt = ", ".join(f"{x:,}" for x in steps) + ("" if all(s["complete"] for s in ss) else f" of {budget:,}")
        who = sorted({f"{'+'.join(c[:7] for c in (s['commit'] or '?').split('+'))}, {s['card']}" for s in ss})
        lines.append(f"| {cell} | {method} | {len(ss)} | {steps_txt} | {_ms(tr)} | {_ms(ev)} | {paper_txt} | {dist} | "
                     f"{'; '.join(who)} |")
    return "\n".join(lines) + "\n"


# Table 1's layout: its six cells (N = 4) and its methods, each as (column title, our variant).
TABLE1_CELLS = tuple(f"{t}-{a}-n4" for t in ("flock", "leader_follower") for a in ("PID", "DYN", "RPM"))
TABLE1_METHODS = (("MAPPO (TrueState)", "truestate"), ("MAPPO (pixels)", "pixels"), ("AE", "ae"),
                  ("beta-VAE", "vae"), ("MA-TRVAE", "trvae"), ("MAPPO + MA2CL", "ma2cl"), ("MAT", "mat"))
FRESH = "env.reset_controller=True"  # fresh PID controllers: the setting that reproduces Table 1 (docs/results.md)
# The physics a Table 1 entry may come from, in order of preference: MJX's contacts (the naming
# physics, which the first rows ran on), then the closed form (training's default since the switch,
# docs/physics.md), alone, with sleeping landmarks, or with those and their fall replayed (a row
# before fewer seeds, then a complete run before a partial one: table1_entry).
CONTACTS = ((), ("env.backend=jax_contacts",), ("env.backend=jax_contacts", "env.sleeping_landmarks=True"),
            ("env.backend=jax_contacts", "env.sleeping_landmarks=True", "env.replay_landmark_fall=True"))


def _method(variant: str, fields) -> str:
    """A method name as ``method_name`` spells it: the fields sorted, none for the paper preset."""
    return f"{variant}[{','.join(sorted(fields))}]" if fields else variant


def table1_candidates(cell: str, variant: str) -> list[list[str]]:
    """The methods that may fill the (cell, variant) entry of Table 1, in groups, preferred first:
    in the PID cells fresh controllers before the original's carry-over; in each group the order
    of ``CONTACTS``."""
    settings = [(FRESH,), ()] if "-PID-" in cell else [()]
    return [[_method(variant, s + c) for c in CONTACTS] for s in settings]


def _entry(ss: list[dict]) -> str:
    tr = _finite(s["final_train_return"] for s in ss)
    if not tr:
        return "n/a"
    txt = f"{np.mean(tr):.1f} ± {np.std(tr):.1f}" if len(tr) > 1 else f"{tr[0]:.1f}"
    steps = min(s["env_steps"] for s in ss)
    part = "" if all(s["complete"] for s in ss) else f", {steps / 1e6:.3g}M of {ss[0]['budget'] / 1e6:.3g}M steps"
    if "env.backend=jax_contacts" in ss[0]["method"]:
        method = ss[0]["method"]
        part += ", closed-form contacts" + (" + sleeping landmarks" if "sleeping_landmarks=True" in method else "")
        part += " (fall replayed)" if "replay_landmark_fall=True" in method else ""
    return f"{txt} ({len(tr)}{part})"


def table1_entry(summaries: list[dict], cell: str, variant: str) -> list[dict]:
    """The seeds of the run that fills a Table 1 entry: the first group of ``table1_candidates``
    with a run, and in it, in the group's order, the first method that is a row (``ROW_SEEDS``
    seeds or more) whose seeds all finished the budget, else the first row, else the first
    method whose seeds all finished, else the first with seeds; [] where no candidate has any.
    So a 5-seed row stopped at 90 % of its budget keeps the entry until a complete row of another
    physics has as many seeds as a row needs, not from its first finished seed on."""
    for group in table1_candidates(cell, variant):
        found = [[s for s in summaries if s["cell"] == cell and s["method"] == m] for m in group]
        found = [ss for ss in found if ss]
        if found:
            return min(found, key=lambda ss: (len(ss) < ROW_SEEDS, not all(s["complete"] for s in ss)))
    return []


def render_table1(summaries: list[dict]) -> str:
    """Markdown in Table 1's layout: a row of ours and a row of the paper's per cell, a column per
    method; ours is the training-episode return (last 10 %, seed mean ± std, seeds in brackets)
    of the paper-preset run, with fresh controllers in the PID cells (``table1_entry``: a row before
    fewer seeds, a complete run before a partial one, then the order of ``CONTACTS``); "not run" where none exists."""
    head = "| cell | | " + " | ".join(t for t, _ in TABLE1_METHODS) + " |"
    lines = [head, "| --- | --- | " + " | ".join("---:" for _ in TABLE1_METHODS) + " |"]
    for cell in TABLE1_CELLS:
        ours, paper = [], []
        for _, variant in TABLE1_METHODS:
            ss = table1_entry(summaries, cell, variant)
            ours.append(_entry(ss) if ss else "not run")
            paper.append(_paper_text(PAPER.get(cell, {}).get(variant)))
        lines.append(f"| {cell} | ours | " + " | ".join(ours) + " |")
        lines.append("| | paper | " + " | ".join(paper) + " |")
    return "\n".join(lines) + "\n"


READINGS = ("train, last 10 %", "eval, last 10 %", "eval, last", "eval, best")


def _readings(ss: list[dict]) -> dict[str, list[float]]:
    """Per seed, four readings of "final episode reward" (spec §9 leaves it open): the last 10 % of
    training's episodes and of the evaluations (the report's two), the last evaluation, and the
    best evaluation of the run (the most generous reading)."""
    evals = [s.get("eval_curve", {}).get("eval_return") or [] for s in ss]
    return dict(zip(READINGS, ([s["final_train_return"] for s in ss], [s["final_eval_return"] for s in ss],
                               [e[-1] if e else float("nan") for e in evals],
                               [max(_finite(e)) if _finite(e) else float("nan") for e in evals])))


def render_readings(summaries: list[dict]) -> str:
    """Markdown: every Table 1 entry that was run under the four readings of ``_readings`` (seed
    mean ± std), beside the paper's value, so that which reading could give the paper's numbers
    shows at a glance. The evaluation curves keep every evaluation of a run with at most
    ``MAX_POINTS`` of them (a paper-budget run has 100 or 50), else the down-sampled ones."""
    lines = ["| cell | method | seeds | " + " | ".join(READINGS) + " | paper |",
             "| --- | --- | ---: | " + " | ".join("---:" for _ in READINGS) + " | ---: |"]
    for cell in TABLE1_CELLS:
        for title, variant in TABLE1_METHODS:
            ss = table1_entry(summaries, cell, variant)
            if not ss:
                continue
            r = _readings(ss)
            lines.append(f"| {cell} | {title} | {len(ss)} | " + " | ".join(_ms(r[n]) for n in READINGS)
                         + f" | {_paper_text(PAPER.get(cell, {}).get(variant))} |")
    return "\n".join(lines) + "\n"


def _mean_band(curves: list[dict], xkey: str, ykey: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Seed mean and std of curves on the union of their x values (each interpolated, NaN outside
    its own range)."""
    grid = np.array(sorted({x for c in curves for x in c[xkey]}), float)
    ys = np.array([np.interp(grid, c[xkey], c[ykey], left=np.nan, right=np.nan) for c in curves])
    return grid, np.nanmean(ys, 0), np.nanstd(ys, 0)


RETURN_LINTHRESH = 10.0  # the return axes' symlog: linear within +-10, logarithmic beyond


def _return_curve(ax, x, m, sd, seen, label: str) -> None:
    """A seed-mean return curve with its std band, clipped to the returns ``seen`` (the band of a
    curve with one crashed seed would otherwise reach far past any return a seed had)."""
    seen = np.asarray(seen, float)
    lo, hi = np.nanmin(seen), np.nanmax(seen)
    ax.plot(x, m, label=label)
    ax.fill_between(x, np.clip(m - sd, lo, hi), np.clip(m + sd, lo, hi), alpha=0.2)


def _return_axis(ax) -> None:
    """Returns span -1 (a flying warm start) to -10^4 (a single crashed iteration): on a linear
    axis one spike flattens every other curve. symlog is linear within +-RETURN_LINTHRESH, log beyond."""
    ax.set_yscale("symlog", linthresh=RETURN_LINTHRESH)
    ax.grid(True, which="major", alpha=0.3)


ROW_SEEDS = 3  # a method with this many seeds in a cell is one of its rows; fewer: an ablation


def cell_figures(summaries: list[dict], cell: str) -> dict[str, list[str]]:
    """Which methods each of ``cell``'s return figures draws, by file-name suffix: ``""`` the rows
    (methods with >= ROW_SEEDS seeds, Fig. 5's comparison); in a Table 1 cell, once it has rows
    besides its Table 1 entries (``table1_entry``), only those entries, one per method, and
    ``"_rows"`` the other rows, each beside its variant's entry (the original's controllers, the
    other physics, an option's row); where the cell has any, ``"_ablations"``: the methods with
    fewer seeds, each beside the row it varies (the same variant's row with the most of its
    settings and none it lacks). A cell without rows draws everything in the one figure."""
    seeds: dict[str, set] = {}
    setting: dict[str, tuple[str, frozenset]] = {}
    for s in summaries:
        if s["cell"] == cell:
            seeds.setdefault(s["method"], set()).add(s["seed"])
            cfg = config_lib.from_dict(s["config"])
            setting[s["method"]] = (cfg.variant, frozenset(settings(cfg)))
    rows = sorted(m for m, k in seeds.items() if len(k) >= ROW_SEEDS)
    few = sorted(m for m in seeds if m not in rows)
    if not rows:
        return {"": sorted(seeds)}
    out = {"": rows}
    if cell in TABLE1_CELLS:
        entries = {v: ss[0]["method"] for _, v in TABLE1_METHODS if (ss := table1_entry(summaries, cell, v))}
        entries = {v: m for v, m in entries.items() if m in rows}
        others = [m for m in rows if m not in entries.values()]
        if entries and others:
            out[""] = sorted(entries.values())
            out["_rows"] = sorted(set(others) | {entries[setting[m][0]] for m in others if setting[m][0] in entries})
    if few:
        shown = set(few)
        for m in few:
            variant, own = setting[m]
            bases = [r for r in rows if setting[r][0] == variant and setting[r][1] <= own]
            if bases:
                shown.add(max(bases, key=lambda r: len(setting[r][1])))
        out["_ablations"] = sorted(shown)
    return out


FIGURE_TITLES = {"": "", "_rows": " other rows", "_ablations": " ablations"}


def plot_cells(summaries: list[dict], out_dir: str) -> list[str]:
    """Fig. 5-style return vs env steps per cell (seed mean, band = std) on a symlog return axis
    (``_return_axis``): one PNG of the cell's rows, one of its other rows and one of its ablations
    where it has them (``cell_figures``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    figures = [(cell, suffix, methods) for cell in sorted({s["cell"] for s in summaries})
               for suffix, methods in cell_figures(summaries, cell).items()]
    for cell, suffix, methods in figures:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
        for method in methods:
            ss = [s for s in summaries if s["cell"] == cell and s["method"] == method]
            for ax, key, ykey in ((axes[0], "curve", "train_return"), (axes[1], "eval_curve", "eval_return")):
                curves = [s[key] for s in ss if s.get(key)]
                if not curves:
                    continue
                grid, m, sd = _mean_band(curves, "env_steps", ykey)
                _return_curve(ax, grid, m, sd, np.concatenate([c[ykey] for c in curves]), f"{method} ({len(curves)})")
        for ax, title in zip(axes, ("training-episode return", "deterministic eval return")):
            ax.set_title(f"{cell}{FIGURE_TITLES[suffix]}: {title}")
            ax.set_xlabel("env steps")
            _return_axis(ax)
        handles, labels = axes[1].get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=7, frameon=False)
        fig.tight_layout(rect=(0, 0.04 * ((len(labels) + 1) // 2) + 0.02, 1, 1))
        path = os.path.join(out_dir, f"results_{cell}{suffix}.png")
        fig.savefig(path, dpi=90, bbox_inches="tight")  # long method names: the legend may be wider than the axes
        plt.close(fig)
        paths.append(path)
    return paths


def wall_clock_curves(summaries: list[dict]) -> dict:
    """Fig. 1's data: {(cell, method, card): (minutes, seed mean, seed std, seeds)} of the
    training-episode return against the run's wall-clock time (compile included)."""
    out = {}
    for key, curves in _wall_curves_by_run_kind(summaries).items():
        t, m, sd = _mean_band(curves, "wall_s", "train_return")
        out[key] = (t / 60.0, m, sd, len(curves))
    return out


def _wall_curves_by_run_kind(summaries: list[dict]) -> dict:
    """{(cell, method, card): [the seeds' wall-clock curves]}, for the keys that have any."""
    out = {}
    for s in summaries:
        if s.get("wall_curve", {}).get("wall_s"):
            out.setdefault((s["cell"], s["method"], s.get("card") or "?"), []).append(s["wall_curve"])
    return dict(sorted(out.items()))


def posterior_curves(summaries: list[dict]) -> dict:
    """Fig. 4's data: {(cell, method): (env steps, mean posterior loss, seeds)} for the methods
    that log one (TRVAE, beta-VAE). A run logs the mean over its seeds, which every seed's summary
    carries, so this is the mean over seeds."""
    out = {}
    for cell, method in sorted({(s["cell"], s["method"]) for s in summaries if s.get("posterior_curve")}):
        curves = [s["posterior_curve"] for s in summaries
                  if (s["cell"], s["method"]) == (cell, method) and s.get("posterior_curve")]
        x, m, _ = _mean_band(curves, "env_steps", "posterior_loss")
        out[(cell, method)] = (x, m, len(curves))
    return out


def beta2_points(summaries: list[dict]) -> dict:
    """Fig. 17's data: {(cell, setting): [(beta2, mean, std, seeds, returns), ...] sorted by beta2},
    the final training-episode returns (``returns``: one per seed) of TRVAE runs that differ from
    each other in ``repr.beta2`` alone (the setting: the method name with beta2 at the paper's
    value). The beta-VAE runs of the same settings are the point beta2 = 0: the ``vae`` variant is
    the same loss without the trust-region term (``model.py``). Settings with fewer than two beta2
    values above 0 are left out (one TRVAE point beside beta-VAE is no sweep)."""
    groups = {}
    paper_beta2 = config_lib.make_config("paper", variant="trvae").repr.beta2
    for s in summaries:
        cfg = config_lib.from_dict(s["config"])
        if s["variant"] == "trvae":
            rest, beta2 = method_name(config_lib.with_values(cfg, {"repr.beta2": paper_beta2})), float(cfg.repr.beta2)
        elif s["variant"] == "vae" and cfg.repr.beta2 == paper_beta2:
            rest, beta2 = method_name(dataclasses.replace(cfg, variant="trvae")), 0.0  # its TRVAE twin's name
        else:
            continue
        groups.setdefault((s["cell"], rest), {}).setdefault(beta2, []).append(s["final_train_return"])
    return {key: [(b, float(np.mean(v)), float(np.std(v)), len(v), list(v)) for b, v in sorted(by_beta.items())]
            for key, by_beta in sorted(groups.items()) if sum(b > 0 for b in by_beta) >= 2}


NOISE_VARIANTS = ("ae", "vae", "trvae")  # Fig. 10's methods (spec algorithm.md §13)


def noise_label(env: config_lib.EnvOptions) -> str:
    """"none", "shared, sigma 10" or "agent, sigma 10,5,2,5": an observation-noise setting."""
    if env.obs_noise == "none":
        return "none"
    return f"{env.obs_noise}, sigma {','.join(f'{x:g}' for x in np.atleast_1d(env.obs_noise_std))}"


def noise_points(summaries: list[dict]) -> dict:
    """Fig. 10's data: {(cell, setting): {noise: {variant: (mean, std, seeds, returns)}}}, the final
    training-episode returns of AE, beta-VAE and TRVAE runs that differ from each other in their
    observation noise alone (``env.obs_noise``, ``env.obs_noise_std``; the setting: the other
    fields that differ from the paper preset, ``noise_label`` naming the noise, "none" first: the
    clean rows of the same setting). Settings without a noisy run are left out."""
    clean = {"env.obs_noise": config_lib.EnvOptions.obs_noise, "env.obs_noise_std": config_lib.EnvOptions.obs_noise_std}
    groups: dict = {}
    for s in summaries:
        if s["variant"] not in NOISE_VARIANTS:
            continue
        cfg = config_lib.from_dict(s["config"])
        rest = ",".join(settings(config_lib.with_values(cfg, clean)))
        groups.setdefault((s["cell"], rest), {}).setdefault(noise_label(cfg.env), {}) \
            .setdefault(s["variant"], []).append(s["final_train_return"])
    out = {}
    for key, by_noise in sorted(groups.items()):
        if set(by_noise) == {"none"}:
            continue
        order = sorted(by_noise, key=lambda n: (n != "none", n))
        out[key] = {n: {v: (float(np.mean(r)), float(np.std(r)), len(r), list(r))
                        for v, r in sorted(by_noise[n].items())} for n in order}
    return out


# Settings that move no drone (docs/physics.md: the replayed fall is the live one's up to
# rounding): Fig. 6's line joins a method's rows with and without them.
SCALING_SAME = ("env.replay_landmark_fall=True",)


def scaling_line(method: str) -> str:
    """The line of Fig. 6 that ``method``'s rows join: its name without ``SCALING_SAME``'s settings."""
    variant, _, fields = method.partition("[")
    return _method(variant, [f for f in fields.rstrip("]").split(",") if f and f not in SCALING_SAME])


def scaling_points(summaries: list[dict]) -> dict:
    """Fig. 6's data: {(task-action, line): [(agents, train mean, train std, eval mean, eval std,
    seeds), ...] sorted by agents}, the final returns (last 10 %) of a method (``scaling_line``)
    at each number of drones it was run with; lines with a single number of drones are left out.
    Where one number of drones has rows of several of a line's methods, the one with the most
    seeds gives the point (ties: the first name)."""
    groups = {}
    for s in summaries:
        task_action = s["cell"].rsplit("-n", 1)[0]
        by_n = groups.setdefault((task_action, scaling_line(s["method"])), {})
        by_n.setdefault(int(s["config"]["agents"]), {}).setdefault(s["method"], []).append(s)
    out = {}
    for key, by_n in sorted(groups.items()):
        if len(by_n) < 2:
            continue
        rows = []
        for n, methods in sorted(by_n.items()):
            ss = max(sorted(methods.items()), key=lambda item: len(item[1]))[1]
            stats = []
            for field in ("final_train_return", "final_eval_return"):
                x = _finite(s[field] for s in ss)
                stats += [float(np.mean(x)), float(np.std(x))] if x else [float("nan"), float("nan")]
            rows.append((n, *stats, len(ss)))
        out[key] = rows
    return out


def plot_extra(summaries: list[dict], out_dir: str) -> list[str]:
    """Fig. 1-style return vs wall-clock, Fig. 4-style posterior loss, Fig. 17-style beta2
    ablation and Fig. 10-style observation noise, one PNG per cell each, and Fig. 6-style return
    vs number of drones, one PNG per task-action, where the summaries hold the data."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []

    def save(fig, name):
        fig.tight_layout()
        path = os.path.join(out_dir, name)
        legends = [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
        # a legend below the axes (legend_below) is outside the figure and out of the layout
        fig.savefig(path, dpi=90, bbox_inches="tight", bbox_extra_artists=legends)
        plt.close(fig)
        paths.append(path)

    def legend_below(ax):
        """The legend under the axes, one entry a line: method names are long, and inside the axes
        a dozen of them hide the curves."""
        ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.2), frameon=False).set_in_layout(False)

    wall, wall_raw = wall_clock_curves(summaries), _wall_curves_by_run_kind(summaries)
    for cell in sorted({k[0] for k in wall}):
        fig, ax = plt.subplots(figsize=(5.5, 3.6))
        if sum(k[0] == cell for k in wall) > 10:  # more curves than the default cycle's 10 colours
            ax.set_prop_cycle(color=plt.cm.tab20.colors)
        for (c, method, card), (t, m, sd, n) in wall.items():
            if c == cell:
                seen = np.concatenate([w["train_return"] for w in wall_raw[(c, method, card)]])
                _return_curve(ax, t, m, sd, seen, f"{method} ({n}, {card})")
        ax.set(title=f"{cell}: training-episode return vs wall-clock", xlabel="minutes (compile included)")
        _return_axis(ax)
        legend_below(ax)
        save(fig, f"results_{cell}_wall.png")
    post = posterior_curves(summaries)
    for cell in sorted({k[0] for k in post}):
        fig, ax = plt.subplots(figsize=(5.5, 3.6))
        for (c, method), (x, m, n) in post.items():
            if c == cell:
                ax.plot(x, m, label=f"{method} ({n} seeds)")
        ax.set(title=f"{cell}: posterior loss (seed mean)", xlabel="env steps", yscale="log")
        legend_below(ax)
        save(fig, f"results_{cell}_posterior.png")
    ablation = beta2_points(summaries)
    for cell in sorted({k[0] for k in ablation}):
        fig, ax = plt.subplots(figsize=(5.5, 3.6))
        for (c, setting), pts in ablation.items():
            if c == cell:
                on = [p for p in pts if p[0] > 0]
                b, m, sd, n = (np.array(v) for v in zip(*(p[:4] for p in on)))
                line = ax.errorbar(b, m, yerr=sd, marker="o", capsize=3,
                                   label=f"{setting}: seed mean ± std ({int(n.min())}-{int(n.max())} seeds)")
                colour = line[0].get_color()
                for p in on:  # each seed, so that a one-seed point is read beside the seeds of the others
                    ax.plot([p[0]] * p[3], p[4], ".", color=colour, alpha=0.5)
                for p in pts:
                    if p[0] == 0:  # beta-VAE: no trust region, drawn as a level (log axis)
                        ax.axhline(p[1], color=colour, ls="--", lw=1,
                                   label=f"beta-VAE (beta2 = 0): seed mean ({p[3]} seeds)")
                        ax.axhspan(p[1] - p[2], p[1] + p[2], color=colour, alpha=0.1)
        ax.set(title=f"{cell}: final training return vs beta2", xlabel="beta2", xscale="log",
               ylabel="training-episode return, last 10 %")
        legend_below(ax)
        save(fig, f"results_{cell}_beta2.png")
    noise = noise_points(summaries)
    for cell in sorted({k[0] for k in noise}):
        keys = [k for k in noise if k[0] == cell]
        fig, axes = plt.subplots(1, len(keys), figsize=(5.5 * len(keys), 3.6), squeeze=False)
        for ax, key in zip(axes[0], keys):
            labels = list(noise[key])
            for j, variant in enumerate(NOISE_VARIANTS):
                at = [(i, noise[key][n][variant]) for i, n in enumerate(labels) if variant in noise[key][n]]
                if not at:
                    continue
                x = np.array([i for i, _ in at]) + 0.2 * (j - 1)
                colour = f"C{j}"  # one colour a method in every panel
                ax.errorbar(x, [p[0] for _, p in at], yerr=[p[1] for _, p in at], fmt="o", capsize=3, color=colour,
                            label=f"{variant} ({min(p[2] for _, p in at)}-{max(p[2] for _, p in at)} seeds)")
                for xi, (_, p) in zip(x, at):  # each seed
                    ax.plot([xi] * p[2], p[3], ".", color=colour, alpha=0.5)
            ax.set_xticks(range(len(labels)), labels, fontsize=7)
            ax.set_xlim(-0.5, len(labels) - 0.5)
            ax.set(title=f"{cell}: final training return vs observation noise" + (f"\n{key[1]}" if key[1] else ""),
                   xlabel="observation noise (0-255 pixel units)", ylabel="training-episode return, last 10 %")
            ax.title.set_fontsize(7 if key[1] else 10)
            legend_below(ax)
        save(fig, f"results_{cell}_noise.png")
    scaling = scaling_points(summaries)
    for task_action in sorted({k[0] for k in scaling}):
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
        for (ta, method), rows in scaling.items():
            if ta == task_action:
                n, tm, ts, em, es, k = (np.array(v) for v in zip(*rows))
                label = f"{method} ({int(k.min())}-{int(k.max())} seeds)"
                axes[0].errorbar(n, tm, yerr=ts, marker="o", capsize=3, label=label)
                axes[1].errorbar(n, em, yerr=es, marker="o", capsize=3, label=label)
        for ax, title in zip(axes, ("training-episode return", "deterministic eval return")):
            ax.set(title=f"{task_action}: final {title} vs drones", xlabel="drones (N)")
            ax.xaxis.get_major_locator().set_params(integer=True)
        legend_below(axes[0])
        save(fig, f"results_{task_action}_scaling.png")
    return paths


BEGIN, END = "<!-- report:begin -->", "<!-- report:end -->"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dirs", nargs="*", help="run directories to add (their summaries replace older ones of the "
                                                "same run, cell, method and seed)")
    ap.add_argument("--replace", action="store_true", help="let a summary replace another run's of the same cell, "
                                                           "method and seed (a rerun)")
    ap.add_argument("--results", default="docs/results", help="folder of the per-seed summaries")
    ap.add_argument("--out", default="docs/results.md", help="markdown file whose report block is rewritten")
    ap.add_argument("--figures", default=None, help="also write the figures (per cell: returns, wall-clock, "
                                                    "posterior loss, beta2; per task-action: drones) into this folder")
    args = ap.parse_args(argv)
    for d in args.run_dirs:
        for p in write_summaries(summarize_run(d), args.results, replace=args.replace):
            print(f"wrote {p}")
    summaries = load_summaries(args.results)
    if not summaries:
        print(f"error: no summaries in {args.results}", file=sys.stderr)
        return 2
    table = (render_table1(summaries)
             + "\nThe same entries under four readings of \"final episode reward\" (seed mean ± std; spec §9):\n\n"
             + render_readings(summaries)
             + "\nEvery (cell, method) with its evaluation reading, commits and cards:\n\n" + render(summaries))
    text = open(args.out).read() if os.path.exists(args.out) else f"# Results\n\n{BEGIN}\n{END}\n"
    if BEGIN not in text or END not in text:
        print(f"error: {args.out} has no {BEGIN} ... {END} block to rewrite", file=sys.stderr)
        return 2
    head, rest = text.split(BEGIN, 1)
    tail = rest.split(END, 1)[1]
    with open(args.out, "w") as f:
        f.write(f"{head}{BEGIN}\n{table}{END}{tail}")
    print(f"wrote the table of {len(summaries)} seed summaries into {args.out}")
    if args.figures:
        os.makedirs(args.figures, exist_ok=True)
        for p in plot_cells(summaries, args.figures) + plot_extra(summaries, args.figures):
            print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
