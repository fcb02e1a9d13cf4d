"""``imr viz --pred PRED --data DIR --scenario ID --out FIG.png`` (or ``--all N --out DIR``).

``--iterations`` draws one panel per decoder iteration from the files ``PRED.iter{i}.parquet``
that ``imr predict --all-iterations`` writes beside ``PRED``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from imr.commands._errors import USER_ERRORS, fail


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pred", type=Path, default=None, help="predictions file (imr predict); omit to draw the data only")
    parser.add_argument("--data", type=Path, required=True, help="the scenes: an imr prep cache, a scenario folder, or a folder of them")
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--scenario", help="scenario id to draw (--out is a .png file)")
    which.add_argument("--all", type=int, metavar="N", help="draw the first N predicted scenes (--out is a folder)")
    parser.add_argument("--out", type=Path, required=True, help="PNG file (--scenario) or folder (--all)")
    parser.add_argument("--iterations", action="store_true",
                        help="one panel per decoder iteration (needs PRED.iter{i}.parquet from imr predict --all-iterations)")
    parser.add_argument("--benchmark", choices=["multi", "single"], default="multi",
                        help="probabilities: joint worlds (multi, default) or per-agent modes (single)")
    parser.add_argument("--agents", choices=["scored", "all"], default="scored", help="whose predictions to draw")
    parser.add_argument("--no-routes", action="store_true",
                        help="do not draw the route alternatives of synthetic scenes (imr synth sidecars)")
    parser.add_argument("--dpi", type=int, default=130, help="PNG resolution (default 130)")


def _iteration_sets(pred: Path):
    """The per-iteration prediction sets beside ``pred``, in iteration order."""
    # lazy: the library loads matplotlib / torch; `imr viz --help` and argument errors stay fast
    from imr.inference.predict import iteration_path
    from imr.inference.predictions import read_predictions

    sets, i = [], 0
    while iteration_path(pred, i).is_file():
        sets.append(read_predictions(iteration_path(pred, i)))
        i += 1
    if not sets:
        raise FileNotFoundError(f"{iteration_path(pred, 0)}: no per-iteration predictions beside {pred}; "
                                "write them with `imr predict --all-iterations`")
    return sets


def _routes(scenes, sid: str):
    """The synthetic route sidecar of scenario ``sid`` when the data are scenario folders that have one."""
    # lazy: the library loads matplotlib / torch; `imr viz --help` and argument errors stay fast
    from imr.inference.predict import ScenarioFolders

    if not isinstance(scenes, ScenarioFolders):
        return None
    try:
        from imr.data.synth import read_sidecar

        return read_sidecar(scenes.folders[scenes.index_of(sid)])
    except (ImportError, FileNotFoundError):
        return None


def _draw(scenes, sid, pset, iter_sets, args):
    # lazy: the library loads matplotlib / torch; `imr viz --help` and argument errors stay fast
    from imr.viz.scene import iterations_figure, scene_figure

    scene = scenes[scenes.index_of(sid)]
    routes = None if args.no_routes else _routes(scenes, sid)
    if iter_sets:
        preds = [p.scene(sid) for p in iter_sets]
        return iterations_figure(scene, preds, [p.iteration for p in iter_sets], args.benchmark, agents=args.agents,
                                 routes=routes)
    return scene_figure(scene, pset.scene(sid) if pset is not None else None, args.benchmark, agents=args.agents,
                        routes=routes)


def run(args: argparse.Namespace) -> int:
    # lazy: the library loads matplotlib / torch; `imr viz --help` and argument errors stay fast
    from imr.inference.predict import open_scenes
    from imr.inference.predictions import read_predictions
    from imr.viz.scene import save_figure

    try:
        if args.iterations and args.pred is None:
            raise ValueError("--iterations needs --pred")
        pset = read_predictions(args.pred) if args.pred is not None else None
        iter_sets = _iteration_sets(args.pred) if args.iterations else None
        scenes = open_scenes(args.data)
        if args.scenario is not None:
            if pset is not None and args.scenario not in set(pset.scenario_ids):
                raise KeyError(f"scenario {args.scenario!r} is not in {args.pred} ({len(pset)} scenes, "
                               f"first: {pset.scenario_ids[:3]}); pick one of its scenarios")
            save_figure(_draw(scenes, args.scenario, pset, iter_sets, args), args.out, args.dpi)
            print(f"imr viz: wrote {args.out}", file=sys.stderr)
            return 0
        if args.all < 1:
            raise ValueError(f"--all {args.all}: draw at least one scene")
        if args.out.suffix.lower() == ".png":
            raise ValueError(f"--all writes one PNG per scene into a folder; {args.out} looks like a file")
        known = set(scenes.scenario_ids)
        ids = pset.scenario_ids if pset is not None else scenes.scenario_ids
        ids = [s for s in ids if s in known]
        if not ids:
            raise KeyError(f"none of the {len(pset)} scenarios of {args.pred} is in {args.data}; "
                           "draw the predictions with the data they were made for")
        for sid in ids[: args.all]:
            save_figure(_draw(scenes, sid, pset, iter_sets, args), args.out / f"{sid}.png", args.dpi)
        print(f"imr viz: wrote {min(args.all, len(ids))} figures to {args.out}", file=sys.stderr)
    except USER_ERRORS as e:
        return fail("viz", e)
    return 0
