"""Command-line tools: ``mu-plan`` and ``mu-update`` (``mu-loadtest`` is in
:mod:`mu_client.loadtest`).

Each takes ``--connect EP`` (repeatable) or ``--zenoh-config FILE`` and defaults to the
service's embedded endpoint ``tcp/127.0.0.1:7447``.

Exit status: 0 on success; 1 when the service answered with an error (its code name,
e.g. ``NO_VALID_PATH``, is printed); 2 on bad usage; 3 when no service answered or
Zenoh failed (``NO_SERVICE``, ``QUERY_TIMEOUT``, ``ZENOH_ERROR``); 4 when
``mu-plan --validate`` found the path invalid.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
from typing import Any, Sequence

from ._base import DEFAULT_ENDPOINT, Plan
from ._sync import PlannerClient
from .errors import MuError, NoService, PlanError, QueryTimeout, TransportError

__all__ = ["plan_main", "update_main", "add_connection_args", "attach_pair_values", "client_from_args",
           "error_name", "parse_pair", "render_plan_png"]

EXIT_OK, EXIT_PLAN_ERROR, EXIT_USAGE, EXIT_TRANSPORT, EXIT_INVALID_PATH = 0, 1, 2, 3, 4


def add_connection_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("connection")
    g.add_argument("--connect", action="append", metavar="EP",
                   help=f"Zenoh endpoint of the service or a router (repeatable; default {DEFAULT_ENDPOINT})")
    g.add_argument("--zenoh-config", metavar="FILE", help="Zenoh json5 config file")
    g.add_argument("--timeout", type=float, default=5.0, metavar="S", help="per-request timeout (default 5 s)")
    g.add_argument("--wait", type=float, default=5.0, metavar="S",
                   help="wait this long for a service to come up (default 5 s; 0: do not wait)")


def client_from_args(args: argparse.Namespace) -> PlannerClient:
    client = PlannerClient(args.connect, config=args.zenoh_config, timeout=args.timeout, wait=args.wait > 0)
    if args.wait > 0:
        try:
            client.wait_for_service(args.wait, map=getattr(args, "map", None))
        except BaseException:
            client.close()
            raise
    return client


def error_name(exc: MuError) -> str:
    if isinstance(exc, PlanError):
        return exc.code.name
    if isinstance(exc, NoService):
        return "NO_SERVICE"
    if isinstance(exc, QueryTimeout):
        return "QUERY_TIMEOUT"
    if isinstance(exc, TransportError):
        return "ZENOH_ERROR"
    return type(exc).__name__.upper()


def _fail(prog: str, exc: MuError, as_json: bool) -> int:
    name = error_name(exc)
    message = getattr(exc, "message", str(exc))
    if as_json:
        body: dict[str, Any] = {"error": name, "message": message}
        if isinstance(exc, PlanError):
            body.update(code=int(exc.code), details=exc.details, map_version=exc.version)
        print(json.dumps(body))
    print(f"{prog}: {name}: {message}", file=sys.stderr)
    return EXIT_PLAN_ERROR if isinstance(exc, PlanError) else EXIT_TRANSPORT


#: Options whose value is a coordinate pair (it may start with "-": ``--start -4,3``).
PAIR_OPTIONS = ("--start", "--goal", "--occupy", "--free")


def attach_pair_values(argv: Sequence[str] | None, options: Sequence[str] = PAIR_OPTIONS) -> list[str]:
    """``["--start", "-4,3"]`` -> ``["--start=-4,3"]``: argparse takes a value that starts
    with ``-`` for an option unless it is glued on with ``=`` (most ROS maps have
    negative world coordinates)."""
    args = list(sys.argv[1:] if argv is None else argv)
    out: list[str] = []
    i = 0
    while i < len(args):
        a = args[i]
        if a in options and i + 1 < len(args) and args[i + 1].startswith("-") and not args[i + 1].startswith("--"):
            out.append(f"{a}={args[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def parse_pair(text: str, *, world: bool = False) -> tuple[Any, Any]:
    """``"r,c"`` -> ``(int, int)``, or ``(float, float)`` with ``world``."""
    parts = text.replace(" ", "").split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected two comma-separated numbers, got {text!r}")
    try:
        if world:
            return float(parts[0]), float(parts[1])
        return int(parts[0]), int(parts[1])
    except ValueError:
        kind = "numbers" if world else "integers"
        raise argparse.ArgumentTypeError(f"expected two {kind}, got {text!r}") from None


# ------------------------------------------------------------------ mu-plan
def render_plan_png(client: PlannerClient, plan: Plan, path: str, *, min_size: int = 512) -> None:
    """Draw ``plan`` over the log-mu field of its goal, fetched as a PNG from the
    service's field query (blocked cells black, free cells shaded by log mu), upscaled;
    path red, start green, goal blue."""
    from PIL import Image, ImageDraw

    from mu_schemas import limits

    info = client.map_info(plan.map)
    k = 1
    while -(-info.height // k) * -(-info.width // k) > limits.MAX_FIELD_CELLS:
        k += 1
    import numpy as np

    fld = client.field(plan.map, plan.goal, downsample=k, format="png")
    with Image.open(io.BytesIO(fld.data)) as img:
        shade = np.asarray(img.convert("L"), dtype=np.float64)
    # 0 = blocked (or unreachable); free cells 1..255 by log mu -> light shades
    grey = np.where(shade > 0, 110.0 + shade * (145.0 / 255.0), 25.0).astype(np.uint8)
    base = Image.fromarray(np.stack([grey] * 3, axis=-1), mode="RGB")
    h, w = fld.shape
    scale = max(1, -(-min_size // max(h, w)))
    base = base.resize((w * scale, h * scale), Image.Resampling.NEAREST)
    draw = ImageDraw.Draw(base)

    def centre(cell: tuple[int, int]) -> tuple[float, float]:
        return ((cell[1] / k + 0.5) * scale, (cell[0] / k + 0.5) * scale)

    pts = [centre(c) for c in plan.cells]
    if len(pts) > 1:
        draw.line(pts, fill=(220, 30, 30), width=max(1, scale // 3))
    rad = max(2, scale // 2)
    for cell, colour in ((plan.start, (30, 200, 30)), (plan.goal, (40, 80, 255))):
        x, y = centre(cell)
        draw.ellipse((x - rad, y - rad, x + rad, y + rad), fill=colour)
    base.save(path)


def _plan_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mu-plan", description="Ask a running mu-service for a plan.")
    p.add_argument("--map", help="map name (e.g. cave)")
    p.add_argument("--start", help="start: row,col (or x,y metres with --world)")
    p.add_argument("--goal", action="append", help="goal: row,col or x,y (repeat for a goal set)")
    p.add_argument("--world", action="store_true", help="start and goal are world x,y in metres")
    p.add_argument("--min-version", type=int, help="refuse (STALE_VERSION) an older map version")
    g = p.add_argument_group("plan options (the PlanRequest's)")
    g.add_argument("--robot-radius", type=float, metavar="M", help="inflate obstacles by this robot radius (metres)")
    g.add_argument("--robot", metavar="NAME", help="a robot profile of the service (mu-service --robot NAME=R)")
    g.add_argument("--tolerance", type=float, metavar="M",
                   help="a blocked goal becomes the nearest reachable free cell within this distance (metres)")
    g.add_argument("--smooth", action="store_true", help="also return the smooth path (smooth_world, smooth_yaw)")
    g.add_argument("--stencil", choices=("uniform", "isotropic"), default="uniform",
                   help="event weights (default uniform: the paper's 1/8)")
    g.add_argument("--goal-yaw", type=float, metavar="RAD",
                   help="heading at the goal (radians, world frame); default: the approach direction")
    g.add_argument("--fresh", action="store_true",
                   help="climb the newest map version's field, waiting for it (default: a field of an older "
                        "version may be used, within the service's bounds; the path is free in the newest)")
    v = p.add_argument_group("validity check (instead of planning)")
    v.add_argument("--validate", metavar="FILE",
                   help="check a path on the map's newest version instead of planning: a JSON file from "
                        "'mu-plan --json' (its cells, or world points with --world, and its map version) or a "
                        "JSON list of [a, b] poses ('-' reads stdin); exit 0 valid, 4 invalid")
    v.add_argument("--max-cost", type=int, default=254, metavar="COST",
                   help="with --validate: a cell of this cost or more is invalid (default 254, as Nav2)")
    v.add_argument("--unknown", choices=("map", "obstacle", "free"), default="map",
                   help="with --validate: unknown cells as the map plans them (default), as obstacles, or free")
    v.add_argument("--path-version", type=int, metavar="V",
                   help="with --validate: the version the path was planned on (default: the file's)")
    p.add_argument("--png", metavar="OUT", help="draw the plan over the goal's field into this PNG")
    p.add_argument("--json", action="store_true", help="print the plan (or the error) as JSON")
    p.add_argument("--check", action="store_true",
                   help="health check: exit 0 when a service answers the status query "
                        "(and serves --map, if given), else 3")
    add_connection_args(p)
    return p


def plan_main(argv: Sequence[str] | None = None) -> int:
    p = _plan_parser()
    args = p.parse_args(attach_pair_values(argv))
    if args.validate:
        return _validate(p, args)
    if not args.check and (not args.map or not args.start or not args.goal):
        p.error("--map, --start and --goal are required (or use --check or --validate)")
    if args.robot is not None and args.robot_radius is not None:
        p.error("give at most one of --robot and --robot-radius")
    try:
        start = None if args.check else parse_pair(args.start, world=args.world)
        goals = [] if args.check else [parse_pair(g, world=args.world) for g in args.goal]
    except argparse.ArgumentTypeError as exc:
        p.error(str(exc))
    try:
        with client_from_args(args) as client:
            if args.check:
                return _check(client, args)
            assert start is not None
            plan = client.plan(args.map, start, goals[0] if len(goals) == 1 else None,
                               goals=goals if len(goals) > 1 else None,
                               coords="world" if args.world else "cell", min_version=args.min_version,
                               robot_radius=args.robot_radius, robot=args.robot, tolerance=args.tolerance,
                               smooth=args.smooth, stencil=args.stencil, goal_yaw=args.goal_yaw,
                               fresh=args.fresh)
            if args.png:
                render_plan_png(client, plan, args.png)
    except MuError as exc:
        return _fail("mu-plan", exc, args.json)
    if args.json:
        print(json.dumps(plan.to_dict()))
    else:
        fv = "" if plan.field_version in (None, plan.version) else f" (field of v{plan.field_version})"
        print(f"{plan.map} v{plan.version}{fv}: {plan.n_steps} steps from {list(plan.start)} to {list(plan.goal)}, "
              f"length {plan.length:.2f} cells ({plan.length_m:.2f} m), d_min {plan.d_min:.2f}, "
              f"d_avg {plan.d_avg:.2f}; {'cached' if plan.cache_hit else 'solved'}, "
              f"service {plan.timings.total_ms:.2f} ms, round trip {plan.latency_ms:.2f} ms")
        print(" ".join(f"{r},{c}" for r, c in plan.cells))
        if plan.yaw:
            print(f"yaw at the start {plan.yaw[0]:.4f} rad, at the goal {plan.yaw[-1]:.4f} rad"
                  + (f"; smooth path of {len(plan.smooth_world)} points" if plan.smooth_world else ""))
        if args.png:
            print(f"drawn to {args.png}")
    return EXIT_OK


def _validate(p: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """``mu-plan --validate FILE``: a validity check of a path instead of a plan."""
    import pathlib

    try:
        text = sys.stdin.read() if args.validate == "-" else pathlib.Path(args.validate).read_text()
        doc = json.loads(text)
    except (OSError, ValueError) as exc:
        p.error(f"--validate: cannot read a JSON path from {args.validate}: {exc}")
    version = args.path_version
    name = args.map
    if isinstance(doc, dict):  # mu-plan --json output
        name = name or doc.get("map")
        path = doc.get("world" if args.world else "cells")
        if version is None and isinstance(doc.get("map_version"), int):
            version = doc["map_version"]
    else:
        path = doc
    if not name:
        p.error("--validate needs --map (or a file from mu-plan --json, which names it)")
    if not isinstance(path, list) or not path:
        p.error(f"--validate: {args.validate} holds no path (a list of [a, b] poses)")
    unknown = {"map": None, "obstacle": True, "free": False}[args.unknown]
    try:
        with client_from_args(args) as client:
            rep = client.validate(name, path, coords="world" if args.world else "cell", version=version,
                                  max_cost=args.max_cost, consider_unknown_as_obstacle=unknown,
                                  robot_radius=args.robot_radius, robot=args.robot)
    except MuError as exc:
        return _fail("mu-plan", exc, args.json)
    if args.json:
        print(json.dumps(rep.model_dump(mode="json")))
    else:
        state = "valid" if rep.valid else f"INVALID at {len(rep.invalid_indices)} of {rep.n_poses} poses"
        print(f"{rep.map} v{rep.version}: the path of {rep.n_poses} poses is {state}; highest cost "
              f"{rep.max_cost}" + ("" if rep.changed_since is None else
                                   f"; the map {'changed' if rep.changed_since else 'did not change'} since "
                                   f"version {version}"))
        if not rep.valid:
            print(f"invalid poses: {' '.join(map(str, rep.invalid_indices[:50]))}"
                  f"{' ...' if len(rep.invalid_indices) > 50 else ''}; first: {rep.reason}")
    return EXIT_OK if rep.valid else EXIT_INVALID_PATH


def _check(client: PlannerClient, args: argparse.Namespace) -> int:
    st = client.status()
    maps = {m.name: m for m in st.maps}
    if args.map and args.map not in maps:
        raise NoService(f"the service {st.instance} does not serve map {args.map!r} (serves {sorted(maps)})",
                        sent=False)
    if args.json:
        print(json.dumps({"ok": True, "instance": st.instance, "uptime_s": st.uptime_s,
                          "maps": {n: m.version for n, m in maps.items()}}))
    else:
        print(f"ok: {st.instance} up {st.uptime_s:.0f} s, maps "
              + ", ".join(f"{n} v{m.version}" for n, m in sorted(maps.items())))
    return EXIT_OK


# ---------------------------------------------------------------- mu-update
def _parse_cells_or_rect(text: str) -> tuple[str, Any]:
    if ":" in text:
        a, _, b = text.partition(":")
        (r0, c0), (r1, c1) = parse_pair(a), parse_pair(b)
        return "rect", (min(r0, r1), min(c0, c1), max(r0, r1), max(c0, c1))
    return "cell", parse_pair(text)


def update_main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mu-update", description="Push a map update to a running mu-service.")
    p.add_argument("--map", required=True, help="map name")
    p.add_argument("--occupy", action="append", default=[], metavar="R,C[:R2,C2]",
                   help="set a cell (or an inclusive rectangle) occupied; repeatable")
    p.add_argument("--free", action="append", default=[], metavar="R,C[:R2,C2]",
                   help="set a cell (or an inclusive rectangle) free; repeatable")
    p.add_argument("--cost", action="append", default=[], metavar="R,C[:R2,C2]=COST",
                   help="set the Nav2 cost (0-255) of a cell or an inclusive rectangle; 253/254 (and 255 "
                        "unless the map plans unknown cells as free) block it; a cost never frees a cell "
                        "(--free does); repeatable")
    p.add_argument("--grid", metavar="FILE", help="replace the whole grid by this map file")
    p.add_argument("--base-version", type=int, help="apply only if the map is at this version")
    p.add_argument("--no-ack", action="store_true", help="publish fire-and-forget instead of waiting for the ack")
    p.add_argument("--json", action="store_true", help="print the acknowledgement as JSON")
    add_connection_args(p)
    args = p.parse_args(attach_pair_values(argv))
    if args.grid and (args.occupy or args.free or args.cost):
        p.error("--grid replaces the whole grid; do not combine it with --occupy/--free/--cost")
    if not (args.grid or args.occupy or args.free or args.cost):
        p.error("give --occupy, --free, --cost or --grid")
    occupied: list[tuple[int, int]] = []
    freed: list[tuple[int, int]] = []
    rects: list[Any] = []
    costs: list[tuple[int, int, int]] = []
    try:
        for t in args.cost:
            where, eq, value = t.rpartition("=")
            try:
                v = int(value)
            except ValueError:
                v = -1
            if not eq or not 0 <= v <= 255:
                raise argparse.ArgumentTypeError(f"--cost expects R,C[:R2,C2]=COST with COST in 0..255, got {t!r}")
            kind, cells = _parse_cells_or_rect(where)
            if kind == "rect":
                rects.append({"r0": cells[0], "c0": cells[1], "r1": cells[2], "c1": cells[3], "cost": v})
            else:
                costs.append((cells[0], cells[1], v))
        for texts, cells, flag in ((args.occupy, occupied, True), (args.free, freed, False)):
            for t in texts:
                kind, value = _parse_cells_or_rect(t)
                if kind == "rect":
                    rects.append((*value, flag))
                else:
                    cells.append(value)
    except argparse.ArgumentTypeError as exc:
        p.error(str(exc))
    grid = None
    if args.grid:
        from .grids import load_grid

        try:
            grid = load_grid(args.grid)
        except Exception as exc:
            print(f"mu-update: cannot load {args.grid}: {exc}", file=sys.stderr)
            return EXIT_USAGE
    kw: dict[str, Any] = dict(set_occupied=occupied, set_free=freed, rects=rects, grid=grid,
                              base_version=args.base_version, set_cost=costs)
    try:
        with client_from_args(args) as client:
            if args.no_ack:
                client.publish_update(args.map, **kw)
                print(json.dumps({"published": True}) if args.json else f"{args.map}: update published")
                return EXIT_OK
            ack = client.update_map(args.map, **kw)
    except MuError as exc:
        return _fail("mu-update", exc, args.json)
    if args.json:
        print(json.dumps(ack.model_dump(mode="json")))
    else:
        print(f"{ack.map}: version {ack.previous_version} -> {ack.version}, {ack.changed} cells changed, "
              f"{ack.cost_changed} costs changed, {ack.n_free} free{', persisted' if ack.persisted else ''}")
    return EXIT_OK
