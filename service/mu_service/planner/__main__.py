"""Offline planner: ``python -m mu_service.planner MAP --start r,c --goal r,c``.

Plans without any service and prints the path and its metrics; ``--png`` draws
the map, log μ, the path, start and goal; ``--json`` prints machine-readable
output.  Exit codes: 0 success, 2 bad arguments or map, 3 planning error (the
error code name is printed).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from .errors import MapLoadError, PlannerError


def _cell(text: str) -> tuple[int, int]:
    try:
        r, c = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ROW,COL, got {text!r}") from None
    return r, c


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mu_service.planner", description=__doc__.splitlines()[0])
    ap.add_argument("map", help="map file: PNG/PGM/JPEG, ROS YAML, or Moving AI .map")
    ap.add_argument("--start", type=_cell, help="start cell ROW,COL (default: a free cell far from the goal)")
    ap.add_argument("--goal", type=_cell, action="append",
                    help="goal cell ROW,COL (repeat for a goal set; default: the free cell nearest the centre)")
    ap.add_argument("--png", help="write a picture of the plan here")
    ap.add_argument("--json", action="store_true", help="print JSON")
    ap.add_argument("--unknown-free", action="store_true", help="treat unknown cells as free")
    ap.add_argument("--corners", choices=("allow", "no-squeeze", "forbid"), default="no-squeeze",
                    help="corner rule for diagonal steps (default no-squeeze: never between two blocked cells; "
                         "forbid: never past a blocked cell, as Moving AI; allow: the paper's model)")
    ap.add_argument("--costmap", help="8-bit greyscale image of Nav2 costs (0-255) of the map's size")
    ap.add_argument("--inflation", metavar="INSCRIBED,INFLATION[,SCALING]",
                    help="add Nav2 inflation costs: inscribed radius, inflation radius (metres) and "
                         "cost_scaling_factor (default 3)")
    ap.add_argument("--cost-weight", type=float, default=None,
                    help="decay rate of the field per cell of cost 252 (default 3; 0 ignores costs)")
    args = ap.parse_args(argv)

    from .core import Planner
    from .grid import GridMap

    from .costs import DEFAULT_COST_WEIGHT

    try:
        grid = GridMap.load(args.map, unknown_as_free=args.unknown_free, costmap=args.costmap)
        if args.inflation:
            vals = [float(v) for v in args.inflation.split(",")]
            if len(vals) not in (2, 3):
                raise ValueError(f"--inflation expects INSCRIBED,INFLATION[,SCALING], got {args.inflation!r}")
            grid = grid.with_inflation(*vals)
        planner_kw = dict(corners=args.corners,
                          cost_weight=DEFAULT_COST_WEIGHT if args.cost_weight is None else args.cost_weight)
    except (MapLoadError, ValueError, PlannerError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        planner = Planner(grid, **planner_kw)  # type: ignore[arg-type]
    except PlannerError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    t_factor = time.perf_counter() - t0
    goals = args.goal or [_default_goal(grid)]
    try:
        field = planner.field(goals if len(goals) > 1 else goals[0])
        start = args.start or _default_start(field, goals[0])
        plan = planner.plan(start, goals if len(goals) > 1 else goals[0], field=field)
    except PlannerError as e:
        if args.json:
            print(json.dumps({"error": e.code, "message": str(e)}))
        else:
            print(f"{e.code}: {e}", file=sys.stderr)
        return 3
    out = {
        "map": str(args.map),
        "shape": list(grid.shape),
        "start": list(start),
        "goal": [list(g) for g in goals],
        "cells": [list(c) for c in plan.cells],
        "world": [list(grid.cell_to_world(r, c)) for r, c in plan.cells],
        "n_steps": plan.n_steps,
        "length": plan.length,
        "d_min": plan.d_min,
        "d_avg": plan.d_avg,
        "residual": field.residual,
        "factor": planner.factor_kind,
        "corners": planner.corners,
        "cost_weight": planner.cost_weight,
        "cost_max": int(max(grid.cost[r, c] for r, c in plan.cells)) if grid.cost is not None else 0,
        "factor_seconds": t_factor,
        "field_seconds": field.seconds,
    }
    if args.png:
        from .render import save_plan_png

        save_plan_png(args.png, grid.occupied, field.log_mu, plan.cells, start, goals)
    if args.json:
        print(json.dumps(out))
    else:
        print(f"map {args.map}: {grid.shape[0]}x{grid.shape[1]}, {planner.n_free} free cells, "
              f"factor {planner.factor_kind} in {t_factor * 1e3:.1f} ms, field in {field.seconds * 1e3:.1f} ms "
              f"(residual {field.residual:.1e})")
        print(f"start {start} -> goal {plan.goal}: {plan.n_steps} steps, length {plan.length:.2f} cells, "
              f"d_min {plan.d_min:.2f}, d_avg {plan.d_avg:.2f}")
        print("path:", " ".join(f"{r},{c}" for r, c in plan.cells))
        if args.png:
            print(f"picture: {args.png}")
    return 0


def _default_goal(grid) -> tuple[int, int]:  # type: ignore[no-untyped-def]
    import numpy as np

    free = np.argwhere(grid.free)
    if len(free) == 0:
        raise SystemExit("error: the map has no free cell")
    h, w = grid.shape
    d = (free[:, 0] - h / 2) ** 2 + (free[:, 1] - w / 2) ** 2
    r, c = free[int(np.argmin(d))]
    return int(r), int(c)


def _default_start(field, goal) -> tuple[int, int]:  # type: ignore[no-untyped-def]
    import numpy as np

    lm = np.where(np.isfinite(field.log_mu), field.log_mu, np.inf)
    r, c = np.unravel_index(int(np.argmin(lm)), lm.shape)
    return int(r), int(c)


if __name__ == "__main__":
    sys.exit(main())
