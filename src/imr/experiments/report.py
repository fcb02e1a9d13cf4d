"""`run_experiment`: one experiment into ``DIR/<name>/`` (markdown + JSON + PNG)."""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Callable, Sequence, TextIO

from imr.experiments.budgets import Budget, get_budget
from imr.experiments.curve import learning_curve
from imr.experiments.eth import base_config_digest, check_overrides, eth_ucy
from imr.experiments.eth_ablation import eth_ablation
from imr.experiments.runner import Workspace
from imr.io import write_json, write_text
from imr.experiments.specs import SYNTH_EXPERIMENTS
from imr.pipeline.machine import machine_info
from imr.pipeline.markers import stage_key


def _experiments() -> dict[str, Callable]:
    return {**SYNTH_EXPERIMENTS, "learning_curve": learning_curve, "eth_ucy": eth_ucy, "eth_ablation": eth_ablation}


EXPERIMENTS = ("loss_ablation", "decoder_ablation", "ensemble", "anchor_ablation", "learning_curve",
               "eth_ucy", "eth_ablation")
ETH_EXPERIMENTS = ("eth_ucy", "eth_ablation")  # the ones --scenes and --set apply to


def command_line(name: str, out: Path, budget: str, seeds: Sequence[int] | None,
                 scenes: Sequence[str] | None = None, protocol: str | None = None,
                 forms: Sequence[str] | None = None, overrides: Sequence[str] | None = None,
                 variants: Sequence[str] | None = None, ledger: str | os.PathLike | None = None,
                 recorded_only: bool = False) -> str:
    """The ``imr experiment`` command that (re)generates this result."""
    cmd = ["imr", "experiment", name, "--out", str(out), "--budget", budget]
    if seeds:
        cmd += ["--seeds", *map(str, seeds)]
    if scenes:
        cmd += ["--scenes", *scenes]
    if protocol:
        cmd += ["--protocol", protocol]
    if forms:
        cmd += ["--forms", *forms]
    if variants:
        cmd += ["--variants", *variants]
    if ledger is not None:
        cmd += ["--ledger", str(ledger)]
    if recorded_only:
        cmd += ["--recorded"]
    for kv in overrides or ():
        cmd += ["--set", kv]
    return shlex.join(cmd)


def variant_name(name: str, overrides: Sequence[str], selection: Sequence[str] = ()) -> str:
    """The results folder of experiment ``name`` under ``overrides`` and a ``selection`` of
    what was run (``key=value`` items, see `selection_items`): ``name`` itself, or e.g.
    ``eth_ucy-loss.regression=mode`` or ``learning_curve-forms=kinematic,seeds=1`` (the items
    joined by ``,``; ``/`` replaced by ``_``). An invocation that runs a subset so writes its
    own table instead of overwriting the full one."""
    items = [*overrides, *selection]
    return name if not items else name + "-" + ",".join(items).replace("/", "_")


def selection_items(seeds: Sequence[int] | None, scenes: Sequence[str] | None,
                    protocol: str | None, forms: Sequence[str] | None,
                    variants: Sequence[str] | None = None, recorded_only: bool = False) -> list[str]:
    """``key=value`` items for the options that narrow an invocation (lists joined by ``+``;
    ``recorded`` for a table of the ledger's runs only)."""
    items = ["recorded"] if recorded_only else []
    if forms:
        items.append("forms=" + "+".join(dict.fromkeys(forms)))
    if variants:
        items.append("variants=" + "+".join(dict.fromkeys(variants)))
    if seeds:
        items.append("seeds=" + "+".join(str(s) for s in seeds))
    if scenes:
        items.append("scenes=" + "+".join(scenes))
    if protocol is not None:
        items.append("protocol=" + protocol)
    return items


def config_digest(name: str, budget: Budget) -> str:
    """A short hash of what experiment ``name`` runs under ``budget`` (its fields, the ETH/UCY
    overrides among them) and, for the ETH/UCY experiments, of the base config those overrides
    change (`imr.experiments.eth.base_config_digest`)."""
    base = base_config_digest(budget.eth_overrides) if name in ETH_EXPERIMENTS else None
    return stage_key("experiment", name, dataclasses.asdict(budget), base)


def keep_previous_table(exp_dir: Path, digest: str) -> Path | None:
    """Rename ``exp_dir`` to ``<exp_dir>@<its digest>`` (``@undigested`` for a table written
    before digests; ``-2``, ``-3``... if taken) when its results.json was made by another config
    than ``digest``; returns the new path, or None when there is nothing to keep aside. The
    folder name holds the command's options, not the config they resolve to: without this, one
    command run before and after a change of the shipped config (or of its --budget) would
    replace the first table with the second."""
    old = exp_dir / "results.json"
    if not old.is_file():
        return None
    try:
        previous = json.loads(old.read_text()).get("config_digest")
    except (ValueError, AttributeError):  # unreadable: keep it aside too
        previous = None
    if previous == digest:
        return None
    name = f"{exp_dir.name}@{previous or 'undigested'}"
    dest, n = exp_dir.with_name(name), 2
    while dest.exists():
        dest, n = exp_dir.with_name(f"{name}-{n}"), n + 1
    exp_dir.rename(dest)
    return dest


def run_experiment(name: str, out: str | os.PathLike, budget: str = "small", seeds: Sequence[int] | None = None,
                   log: TextIO | None = None, scenes: Sequence[str] | None = None,
                   protocol: str | None = None, forms: Sequence[str] | None = None,
                   overrides: Sequence[str] | None = None, variants: Sequence[str] | None = None,
                   ledger: str | os.PathLike | None = None, recorded_only: bool = False) -> Path:
    """Run experiment ``name`` into ``out`` (sub-runs reused from ``out/work/<budget>``); returns
    the path of ``out/<variant_name>/results.md``. ``seeds`` replace the budget's seeds (ensemble: members;
    eth_ucy: its ``eth_seeds``); ``scenes`` (eth_ucy only) a subset of the budget's leave-one-out
    scenes (eth_ablation too); ``protocol`` (eth_ucy only, ``peers`` or ``sgan``) the test set of
    the main table; ``forms`` (learning_curve only, `CURVE_FORMS`) the forms trained and scored;
    ``variants`` (eth_ablation only, `ETH_VARIANTS`) the variants trained and compared;
    ``overrides`` (eth_ucy and eth_ablation, ``KEY=VALUE`` run-config overrides: an ablation
    variant, or the base the eth_ablation variants change) go into every run's config, and the
    result into ``out/<variant_name>``; so do the tables of an invocation narrowed by ``seeds``,
    ``scenes``, ``protocol``, ``forms`` or ``variants`` (e.g.
    ``out/learning_curve-forms=kinematic,seeds=1``), so that it never overwrites another's.
    ``ledger`` (eth_ucy and eth_ablation): the run ledger runs are read from and recorded in
    (`imr.experiments.ledger`); it changes no result, so it is not part of the folder name.
    ``recorded_only`` (with ``ledger``): train nothing, and tabulate the runs the ledger holds
    (the rest shown as not run), into ``out/<name>-recorded...``: a table of work spread over
    sittings, safe to make while other processes train the missing runs."""
    table = _experiments()
    if name not in table:
        raise ValueError(f"unknown experiment {name!r}; choose one of {list(EXPERIMENTS)}")
    b = get_budget(budget)
    if scenes:
        unknown = sorted(set(scenes) - set(b.eth_scenes))
        if name not in ETH_EXPERIMENTS or unknown:
            raise ValueError(f"--scenes is for eth_ucy and eth_ablation, a subset of {list(b.eth_scenes)}; got {list(scenes)}")
        b = dataclasses.replace(b, eth_scenes=tuple(s for s in b.eth_scenes if s in scenes))
    if protocol is not None:
        if name != "eth_ucy":
            raise ValueError(f"--protocol is for eth_ucy only; got it for {name}")
        b = dataclasses.replace(b, eth_protocol=protocol)  # Budget checks the name
    if forms:
        if name != "learning_curve":
            raise ValueError(f"--forms is for learning_curve only; got it for {name}")
        b = dataclasses.replace(b, curve_forms=tuple(dict.fromkeys(forms)))  # Budget checks the names
    if variants:
        if name != "eth_ablation":
            raise ValueError(f"--variants is for eth_ablation only; got it for {name}")
        b = dataclasses.replace(b, eth_variants=tuple(dict.fromkeys(variants)))  # Budget checks the names
    if overrides:
        if name not in ETH_EXPERIMENTS:
            raise ValueError(f"--set is for eth_ucy and eth_ablation only (ablation variants); got it for {name}")
        check_overrides(tuple(overrides))
        b = dataclasses.replace(b, eth_overrides=tuple(overrides))
    if ledger is not None:
        if name not in ETH_EXPERIMENTS:
            raise ValueError(f"--ledger is for eth_ucy and eth_ablation only; got it for {name}")
        if Path(ledger).exists() and not Path(ledger).is_dir():
            raise ValueError(f"--ledger {ledger}: not a folder")
    if recorded_only and ledger is None:
        raise ValueError("--recorded reads the runs of a run ledger: give --ledger (e.g. results/ledger)")
    out = Path(out)
    if seeds is not None and name == "ensemble" and len(seeds) < 2:
        raise ValueError("ensemble: give at least 2 --seeds (ensemble members)")
    default_seeds = {"ensemble": b.ensemble_seeds, "eth_ucy": b.eth_seeds, "eth_ablation": b.eth_seeds}.get(name, b.seeds)
    use_seeds = tuple(seeds) if seeds else default_seeds
    ws = Workspace(out / "work" / b.name, b, sys.stderr if log is None else log,
                   None if ledger is None else Path(ledger), recorded_only=recorded_only)
    exp_dir = out / variant_name(name, overrides or (),
                                 selection_items(seeds, scenes, protocol, forms, variants, recorded_only))
    digest = config_digest(name, b)
    if (kept := keep_previous_table(exp_dir, digest)) is not None:
        ws.say(f"{name}: {exp_dir} holds a table of another config; kept it as {kept}")
    exp_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    result = table[name](ws, exp_dir, use_seeds)
    seconds = time.perf_counter() - t0
    machine = machine_info()
    cmd = command_line(name, out, b.name, seeds, scenes, protocol, forms, overrides, variants, ledger, recorded_only)
    date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    head = [f"# {name} (budget {b.name})", "",
            f"Regenerate: `{cmd}` (finished sub-runs in `{ws.root}` are reused).", "",
            f"Machine: {machine['nproc']} usable cores ({machine['cpu']}), torch {machine['torch']}, "
            f"{b.threads} torch thread(s), GPU: {machine['gpu']}. Date: {date}. This run took {seconds:.0f} s.", "",
            f"Budget: {b}", ""]
    body = "\n\n".join(result.sections)
    figs = "\n".join(f"![{f.stem}]({f.name})" for f in result.figures)
    write_text(exp_dir / "results.md", "\n".join(head) + body + "\n\n" + figs + "\n")
    write_json(exp_dir / "results.json", {"experiment": name, "budget": b.name, "seeds": list(use_seeds),
                                          "command": cmd, "config_digest": digest, "machine": machine, "date": date,
                                          "seconds": seconds, **result.data})
    ws.say(f"{name}: wrote {exp_dir / 'results.md'} in {seconds:.0f} s")
    return exp_dir / "results.md"
