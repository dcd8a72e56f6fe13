"""``mu-service``: the planning microservice over Zenoh.

    mu-service --map maps/cave.png [--map NAME=PATH ...] [--zenoh-config FILE]
               [--listen EP ...] [--connect EP ...] [--state-dir DIR] [--workers N]
               [--cache-mb MB] [--memory-mb MB] [--queue-size N] [--log-level LEVEL]
               [--corners RULE] [--cost-weight W] [--map-option NAME:KEY=VALUE ...]
               [--max-stale-versions N] [--max-stale-ms MS] [--refresh-cpu SHARE]
               [--background-nice N] [--log-slow-ms MS] [--ack-wait-ms MS]

A map given as ``PATH`` is named after the file stem (``maps/cave.png`` -> ``cave``).
An image with a ROS map YAML of the same stem beside it (``maps/cave.yaml`` whose
``image`` is that file) is loaded through the YAML, so resolution and origin apply.

With ``--memory-mb`` every map is estimated before any is factorized; a map that does
not fit is refused with a message naming its estimate and the budget, exit status 2
(see :mod:`mu_service.budget`).

Per-map settings (:data:`MAP_OPTIONS`), from the weakest to the strongest: the
``--corners`` / ``--cost-weight`` defaults, the map YAML's own keys ``corners`` and
``cost_weight`` (Nav2 ignores them), then ``--map-option NAME:KEY=VALUE``.  The cost
layer: the YAML's ``mode: scale``, ``costmap`` and ``inflation`` keys (see
:class:`~mu_service.planner.grid.GridMap`), or ``--map-option NAME:costmap=PATH`` and
``--map-option NAME:inflation=INSCRIBED,INFLATION[,SCALING]`` (metres).  A map's own
staleness time bound: ``--map-option NAME:max_stale_ms=MS``, which wins over
``--max-stale-ms`` and the bound by size.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

__all__ = ["main", "parse_args", "resolve_map_spec", "map_settings", "map_time_bounds", "MAP_OPTIONS"]

#: keys of ``--map-option NAME:KEY=VALUE``
MAP_OPTIONS = ("corners", "cost_weight", "costmap", "inflation", "unknown_free", "max_stale_ms")

log = logging.getLogger("mu_service")

_IMAGE_SUFFIXES = {".png", ".pgm", ".jpg", ".jpeg", ".ppm", ".pnm", ".bmp"}


def resolve_map_spec(spec: str) -> tuple[str, Path]:
    """``NAME=PATH`` or ``PATH`` -> ``(name, path to load)``."""
    from mu_schemas import validate_map_name

    if "=" in spec:
        name, _, path_text = spec.partition("=")
        path = Path(path_text)
    else:
        path = Path(spec)
        name = path.stem
    validate_map_name(name)
    if path.suffix.lower() in _IMAGE_SUFFIXES:
        for suffix in (".yaml", ".yml"):
            side = path.with_suffix(suffix)
            if side.is_file() and _yaml_points_to(side, path):
                return name, side
    return name, path


def _yaml_points_to(yaml_path: Path, image: Path) -> bool:
    try:
        import yaml

        doc = yaml.safe_load(yaml_path.read_text(encoding="utf-8"))
        target = Path(os.path.expanduser(str(doc.get("image", ""))))
        if not target.is_absolute():
            target = yaml_path.parent / target
        return target.resolve() == image.resolve()
    except Exception:
        return False


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="mu-service", description="mu-planner path-planning service over Zenoh")
    p.add_argument("--map", action="append", required=True, metavar="[NAME=]PATH",
                   help="map file to serve (repeatable); NAME defaults to the file stem")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh json5 config file")
    p.add_argument("--listen", action="append", metavar="EP",
                   help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447 without a config file)")
    p.add_argument("--connect", action="append", metavar="EP", help="endpoint to connect to (repeatable)")
    p.add_argument("--multicast", action="store_true",
                   help="enable multicast scouting (off by default without a config file)")
    p.add_argument("--state-dir", metavar="DIR", help="persist every map version here and resume from it")
    p.add_argument("--set-aside-bad-state", action="store_true",
                   help="when a map's state file in --state-dir is unusable (corrupt, truncated, another "
                        "shape), rename it to NAME.state.bad-TIME and start that map from its map file at "
                        "version 0, instead of refusing to start")
    p.add_argument("--workers", type=int, default=max(1, os.cpu_count() or 1), help="planning worker threads")
    p.add_argument("--cache-mb", type=float, default=None,
                   help="field cache capacity (MiB; default: 64 fields of the largest map, 256 MiB to 1 GiB, "
                        "shrunk to fit --memory-mb)")
    p.add_argument("--memory-mb", type=float, default=None, metavar="MB",
                   help="memory budget of the whole process (MiB): maps, factors, kept update matrices, "
                        "the field cache and robot footprint variants are chosen to fit it, and a map that "
                        "cannot fit is refused at start-up (default: unlimited)")
    p.add_argument("--robot", action="append", default=[], metavar="NAME=RADIUS",
                   help="a named robot profile: requests with robot=NAME plan with obstacles "
                        "inflated by RADIUS metres (repeatable)")
    p.add_argument("--queue-size", type=int, default=1024,
                   help="bounded request queue; beyond it queries get OVERLOADED")
    p.add_argument("--deadline-ms", type=float, default=5000.0,
                   help="deadline of requests that give none (ms)")
    p.add_argument("--max-stale-versions", type=int, default=64, metavar="N",
                   help="a plan may climb the field of a map version at most N versions behind the newest "
                        "(its path is always free in the newest; default 64, 0: newest only)")
    p.add_argument("--max-stale-ms", type=float, default=None, metavar="MS",
                   help="... and superseded at most MS milliseconds ago, on every map (default: by each map's size, "
                        "5 s per 200,000 free cells, 5-60 s: 5 s at 512x512, 19.7 s at 1024x1024; "
                        "--map-option NAME:max_stale_ms=MS sets one map's)")
    p.add_argument("--refresh-cpu", type=float, default=0.75, metavar="SHARE",
                   help="share of one core the background refresh of cached fields may use "
                        "(default 0.75; 0: fields are only re-solved when a plan needs them)")
    p.add_argument("--background-nice", type=int, default=10, metavar="N",
                   help="OS priority (nice value, 0-19; at least the process's own) of the background work: the refresh of cached "
                        "fields and the refactorizations after map updates, so that under CPU contention "
                        "plans go first (default 10; 0: the same priority as plans; Linux only)")
    p.add_argument("--ack-wait-ms", type=float, default=1000.0, metavar="MS",  # engine.DEFAULT_ACK_WAIT_MS
                   help="how long a map update's acknowledgement may wait for its version's factorization "
                        "(default 1000): an acknowledged version is then one plans climb at once, and no "
                        "plan waits for a factorization; updates queued meanwhile are coalesced and "
                        "acknowledged together. Past MS the version is installed anyway (plans that need "
                        "it wait for its factor). 0: installed and acknowledged once persisted")
    p.add_argument("--log-slow-ms", type=float, default=0.0, metavar="MS",
                   help="log every plan that takes at least MS ms from arrival to reply, with where the "
                        "time went: queued, waiting for a factorization, solving fields, retries; at most 20 "
                        "lines a second (default 0: off)")
    p.add_argument("--no-replicas", action="store_true",
                   help="serve only the shared keys: no per-replica keys, no leader election or "
                        "replica sync (an instance that must never take part in a replica set)")
    p.add_argument("--replica-key", metavar="FILE",
                   help="the deployment's replica secret (a Docker secret or a read-only mounted file, "
                        ">= 16 bytes): instances with the same key form a replica set (one leader per "
                        "map, authenticated events, forwards and catch-up). Without it this is a single "
                        "instance that synchronizes with, and defers to, no other")
    p.add_argument("--zenoh-threads", type=int, default=1, metavar="N",
                   help="run all of Zenoh's thread pools on one runtime of N threads (default 1, "
                        "the fastest on small hosts; 0: Zenoh's default pools; an explicit "
                        "ZENOH_RUNTIME environment variable wins)")
    p.add_argument("--corners", choices=("no-squeeze", "forbid", "allow"), default="no-squeeze",
                   help="corner rule of maps that set none (default no-squeeze: never diagonally between two "
                        "blocked cells; forbid: never past a blocked cell, as Moving AI; allow: the paper's model)")
    p.add_argument("--cost-weight", type=float, default=3.0, metavar="W",
                   help="decay rate of the field per cell of cost 252, for maps that set none (default 3; "
                        "0 ignores costs)")
    p.add_argument("--map-option", action="append", default=[], metavar="NAME:KEY=VALUE",
                   help=f"a per-map setting (repeatable); KEY is one of {', '.join(MAP_OPTIONS)}")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    args = p.parse_args(argv)
    if (args.workers < 1 or args.queue_size < 1 or (args.cache_mb is not None and not args.cache_mb >= 0)
            or not args.deadline_ms > 0 or (args.memory_mb is not None and not args.memory_mb > 0)):
        p.error("--workers and --queue-size must be >= 1, --cache-mb >= 0, --deadline-ms > 0, --memory-mb > 0")
    if not 0 <= args.cost_weight <= 20:
        p.error(f"--cost-weight must be in [0, 20], got {args.cost_weight}")
    from mu_service.refresh import INSTALL_HISTORY

    if not 0 <= args.max_stale_versions <= INSTALL_HISTORY:
        p.error(f"--max-stale-versions must be within 0..{INSTALL_HISTORY}, got {args.max_stale_versions}")
    if args.max_stale_ms is not None and not (args.max_stale_ms >= 0 and args.max_stale_ms < float("inf")):
        p.error(f"--max-stale-ms must be a finite number >= 0, got {args.max_stale_ms}")
    if not 0 <= args.background_nice <= 19:
        p.error(f"--background-nice must be within 0..19, got {args.background_nice}")
    if not 0.0 <= args.refresh_cpu <= 1.0:
        p.error(f"--refresh-cpu must be within [0, 1], got {args.refresh_cpu}")
    if not (args.ack_wait_ms >= 0 and args.ack_wait_ms < float("inf")):
        p.error(f"--ack-wait-ms must be a finite number >= 0, got {args.ack_wait_ms}")
    if not (args.log_slow_ms >= 0 and args.log_slow_ms < float("inf")):
        p.error(f"--log-slow-ms must be a finite number >= 0, got {args.log_slow_ms}")
    return args


def _peek_shape(path: Path) -> tuple[int, int] | None:
    """(height, width) of a map file from its header, without decoding it (None if unknown)."""
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            doc = yaml.safe_load(path.read_text(encoding="utf-8"))
            image = Path(os.path.expanduser(str(doc["image"])))
            path = image if image.is_absolute() else path.parent / image
        if path.suffix.lower() == ".map":
            with open(path, "rb") as fh:
                head = fh.read(256).decode("ascii", "replace").split("\n")
            dims = {ln.split()[0]: int(ln.split()[1]) for ln in head[1:3] if len(ln.split()) == 2}
            return dims["height"], dims["width"]
        from PIL import Image

        with Image.open(path) as img:  # reads the header only
            return int(img.height), int(img.width)
    except Exception:
        return None




def map_settings(specs: list[str], names: list[str]) -> dict[str, dict[str, str]]:
    """``--map-option NAME:KEY=VALUE`` values by map name; ValueError naming a bad one."""
    out: dict[str, dict[str, str]] = {n: {} for n in names}
    for spec in specs:
        name, sep, rest = spec.partition(":")
        key, eq, value = rest.partition("=")
        if not sep or not eq or not name or not key:
            raise ValueError(f"--map-option expects NAME:KEY=VALUE, got {spec!r}")
        if name not in out:
            raise ValueError(f"--map-option {spec!r}: no map named {name!r} (maps: {', '.join(names)})")
        if key not in MAP_OPTIONS:
            raise ValueError(f"--map-option {spec!r}: unknown key {key!r}; expected one of {', '.join(MAP_OPTIONS)}")
        out[name][key] = value
    return out


def map_time_bounds(options: dict[str, dict[str, str]]) -> dict[str, float]:
    """Each map's own staleness time bound (``--map-option NAME:max_stale_ms=MS``), by
    name; ValueError naming a value that is not a finite number >= 0."""
    out: dict[str, float] = {}
    for name, opts in options.items():
        if "max_stale_ms" not in opts:
            continue
        raw = opts["max_stale_ms"]
        try:
            ms = float(raw)
        except ValueError:
            ms = float("nan")
        if not (ms >= 0 and math.isfinite(ms)):
            raise ValueError(f"--map-option {name}:max_stale_ms must be a finite number >= 0, got {raw!r}")
        out[name] = ms
    return out


def _yaml_keys(path: Path) -> dict[str, Any]:
    """The map YAML's ``corners`` and ``cost_weight`` keys ({} for other files)."""
    if path.suffix.lower() not in (".yaml", ".yml"):
        return {}
    try:
        import yaml

        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except Exception:
        return {}  # the loader reports the file's problems
    return {k: doc[k] for k in ("corners", "cost_weight") if isinstance(doc, dict) and doc.get(k) is not None}


def load_map(path: Path, options: dict[str, str], default_corners: str,
             default_cost_weight: float) -> tuple[Any, str, float]:
    """(grid, corners, cost_weight) of one ``--map``, its YAML keys and ``--map-option`` s
    applied; raises MapLoadError or ValueError naming the problem."""
    from mu_service.planner import GridMap
    from mu_service.planner.costs import check_cost_weight
    from mu_service.planner.errors import PlannerError
    from mu_service.planner.operator import CORNER_RULES

    unknown_free = options.get("unknown_free", "false").lower()
    if unknown_free not in ("true", "false", "1", "0", "yes", "no"):
        raise ValueError(f"map option unknown_free must be true or false, got {unknown_free!r}")
    grid = GridMap.load(path, unknown_as_free=unknown_free in ("true", "1", "yes"), costmap=options.get("costmap"))
    if "inflation" in options:
        try:
            vals = [float(v) for v in options["inflation"].split(",")]
        except ValueError:
            vals = []
        if len(vals) not in (2, 3):
            raise ValueError(f"map option inflation expects INSCRIBED,INFLATION[,SCALING] metres, "
                             f"got {options['inflation']!r}")
        try:
            grid = grid.with_inflation(*vals)
        except PlannerError as exc:
            raise ValueError(f"map option inflation: {exc}") from None
    keys = _yaml_keys(path)
    corners = options.get("corners", keys.get("corners", default_corners))
    if corners not in CORNER_RULES:
        raise ValueError(f"{path}: corner rule {corners!r}; expected one of {', '.join(CORNER_RULES)}")
    weight: Any = options.get("cost_weight", keys.get("cost_weight", default_cost_weight))
    try:
        weight = check_cost_weight(float(weight))
    except (PlannerError, TypeError, ValueError):
        raise ValueError(f"{path}: cost_weight must be a number in [0, 20], got {weight!r}") from None
    return grid, str(corners), weight


def _listen_endpoints(args: argparse.Namespace) -> list[str]:
    """The endpoints this service will listen on (as build_config will set them)."""
    if args.listen:
        return list(args.listen)
    if not args.zenoh_config:
        from mu_service.server import DEFAULT_ENDPOINT

        return [DEFAULT_ENDPOINT]
    try:
        import json

        import zenoh

        value = json.loads(zenoh.Config.from_file(args.zenoh_config).get_json("listen/endpoints"))
    except Exception:
        return []
    if isinstance(value, dict):  # per-mode endpoints: {router: [...], peer: [...], client: [...]}
        value = [ep for eps in value.values() for ep in (eps or [])]
    return [str(ep) for ep in value or []]


def port_in_use(endpoint: str) -> bool:
    """True when a ``tcp/``, ``tls/``, ``ws/`` or ``quic/`` HOST:PORT endpoint's port is taken."""
    import socket

    proto, _, rest = endpoint.partition("/")
    addr = rest.split("#", 1)[0]
    host, sep, port_text = addr.rpartition(":")
    if proto not in ("tcp", "tls", "ws", "quic", "udp") or not sep or not port_text.isdigit():
        return False
    port = int(port_text)
    if port == 0:
        return False
    host = host.strip("[]") or "0.0.0.0"
    kind = socket.SOCK_DGRAM if proto in ("quic", "udp") else socket.SOCK_STREAM
    try:
        infos = socket.getaddrinfo(host, port, type=kind)
    except OSError:
        return False
    for family, socktype, proto_no, _canon, sockaddr in infos[:1]:
        with socket.socket(family, socktype, proto_no) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind(sockaddr)
            except OSError as exc:
                import errno

                return exc.errno == errno.EADDRINUSE
    return False


def _port_hint(endpoint: str) -> str:
    return (f"{endpoint} is already in use (another mu-service, or another Zenoh peer or router, listens "
            f"there). Stop it, or listen elsewhere: --listen tcp/127.0.0.1:7448 (clients then connect "
            f"to that endpoint, e.g. mu-plan --connect tcp/127.0.0.1:7448)")


#: Seconds of kernel loading after which the start says it is compiling them (loading
#: them from the cache takes 0.5-2 s on a loaded 2-core machine; compiling them, ~40 s).
_COMPILE_NOTICE_S = 3.0


def numba_cache_location() -> str:
    """Where numba keeps the compiled kernels, in words."""
    where = os.environ.get("NUMBA_CACHE_DIR")
    if where:
        return where
    from mu_service import planner

    pkg = Path(planner.__file__).parent / "__pycache__"
    if os.access(pkg.parent, os.W_OK):
        return str(pkg)
    return str(Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "numba")


#: the tiny map both warm-ups plan and update on
_WARM_GRID = """
    ......
    .##...
    ......
    ...#..
    ......
"""


def warm_kernels(say: Any) -> float:
    """Load the planner's numba kernels (compiling them on a first start) by planning on
    a tiny map, so that neither the first map nor the first plan waits for the compiler.
    Says so (``say``) when it takes longer than a moment; returns the seconds taken."""
    done = threading.Event()

    def notice() -> None:
        if not done.wait(_COMPILE_NOTICE_S):
            say(f"mu-service: compiling the planner's kernels (numba, first start only: about 40 s on 2 cores); "
                f"cached in {numba_cache_location()} for the next start")

    threading.Thread(target=notice, name="mu-compile-notice", daemon=True).start()
    t0 = time.perf_counter()
    try:
        from mu_service import _hot
        from mu_service.planner import GridMap, Planner

        grid = GridMap.from_ascii(_WARM_GRID)
        planner = Planner(grid)
        planner.plan((0, 0), (4, 5), field=planner.field((4, 5)))
        planner.verify()
        _hot.warm()
        # and the service's own request path, the cached-plan shortcut included (its
        # kernels take other argument types than the planner's)
        from mu_schemas import packb
        from mu_service.engine import Engine

        engine = Engine(cache_mb=1)
        try:
            engine.add_map("warm-up", grid, planner=planner)
            for cached_only in (False, True):
                engine.handle("plan", "warm-up", packb({"start": [0, 0], "goal": [4, 5]}), cached_only=cached_only)
        finally:
            engine.close()
    finally:
        done.set()
    return time.perf_counter() - t0


def warm_update_kernels() -> float:
    """Load (on a first start: compile) the kernels of map updates and of the background
    refresh: a partial refactorization, a batched solve, a lazy field, and an engine update
    on a tiny map with plans on it (a path the update cuts and one it leaves alone).  Without
    this, the first update after a first start waited for their compilation (8.9 s to a
    fresh plan; ``bench/results/first_start.md``), longer than a plan's default deadline.
    Returns the seconds taken.  :func:`warm_update_kernels_in_background` runs it after
    the service is ready, so that it does not delay the start."""
    import numpy as np

    from mu_schemas import packb
    from mu_service.engine import Engine
    from mu_service.planner import GridMap, Planner
    from mu_service.planner.metrics import obstacle_distance, obstacle_distance_updated

    t0 = time.perf_counter()
    grid = GridMap.from_ascii(_WARM_GRID)
    planner = Planner(grid)
    updated = planner.updated(grid.with_cells(occupied=[(0, 5)]))
    updated.fields([(4, 5), (0, 0)])
    # the obstacle distance's update around a change (a map larger than the window)
    open_map = np.zeros((64, 64), dtype=bool)
    closed = open_map.copy()
    closed[32, 32] = True
    obstacle_distance_updated(obstacle_distance(open_map), closed, np.array([32]), np.array([32]))
    lazy = updated.lazy_field((4, 5))  # what a plan whose path an update cut climbs
    if lazy is not None:  # as the engine: the start's value first, then the ascent
        lazy.reach((0, 0))
        lazy.ascend(updated.moves, (0, 0))
    engine = Engine(cache_mb=1)
    quiet = _QuietWarmUp()  # the warm-up map's own log lines are not the service's news
    log.addFilter(quiet)
    try:
        engine.add_map("warm-up", grid, planner=planner)
        engine.handle("plan", "warm-up", packb({"start": [0, 0], "goal": [4, 5]}))
        ack = engine.handle("update", "warm-up", packb({"set_occupied": [[0, 2]]}))
        if ack is not None and ack.ok:
            engine.maps["warm-up"].wait_ready(1, time.monotonic() + 600)
            for cached_only in (False, True):
                for start in ([0, 0], [4, 0]):
                    engine.handle("plan", "warm-up", packb({"start": start, "goal": [4, 5]}),
                                  cached_only=cached_only)
    finally:
        engine.close()
        log.removeFilter(quiet)
    return time.perf_counter() - t0


class _QuietWarmUp(logging.Filter):
    """Drops the log records about the warm-up's own map (``map 'warm-up' version 1
    factorized ...``), whichever thread logs them."""

    def filter(self, record: logging.LogRecord) -> bool:
        args = record.args
        return not (isinstance(args, tuple) and args[:1] == ("warm-up",))


def warm_update_kernels_in_background() -> threading.Thread:
    """:func:`warm_update_kernels` on a daemon thread (logged at INFO when done; a first
    map update meanwhile waits for the compiler as before, no longer)."""
    def run() -> None:
        try:
            log.info("update and refresh kernels ready in %.1f s", warm_update_kernels())
        except Exception:  # a warm-up failure must not stop the service
            log.exception("warming the update kernels failed")

    t = threading.Thread(target=run, name="mu-warm-updates", daemon=True)
    t.start()
    return t


def _factorize(engine: Any, name: str, grid: Any, console: Any, corners: str = "no-squeeze",
               cost_weight: float = 3.0) -> Any:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    if not console.is_terminal:  # a log, not a terminal: no bar (rich leaves a blank line), one call
        return engine.add_map(name, grid, corners=corners, cost_weight=cost_weight)
    label = f"{name} ({grid.height}x{grid.width})"
    with Progress(TextColumn("{task.fields[what]} [bold]{task.description}"), BarColumn(),
                  TextColumn("{task.percentage:>3.0f}%"), TimeElapsedColumn(), TextColumn("eta"),
                  TimeRemainingColumn(), console=console, transient=True) as progress:
        task = progress.add_task(label, total=1.0, what="factorizing")

        def report(done: float) -> None:
            if done >= 1.0:  # then verify(): certificates, perhaps a switch to the log-domain factor
                progress.update(task, completed=None, total=None, what="checking the factor of")
            else:
                progress.update(task, completed=float(done))

        slot = engine.add_map(name, grid, progress=report, corners=corners, cost_weight=cost_weight)
    return slot


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from rich.console import Console

    console = Console(stderr=True, highlight=False, soft_wrap=True)
    out = Console(highlight=False, soft_wrap=True)

    from mu_schemas.runtime import apply_runtime

    if args.zenoh_threads < 0:
        console.print(f"mu-service: error: --zenoh-threads must be >= 0, got {args.zenoh_threads}")
        return 2
    apply_runtime(args.zenoh_threads)  # before the first Zenoh session of this process

    from mu_service.engine import Engine
    from mu_service.planner import MapLoadError
    from mu_service.server import Server, build_config
    from mu_service.store import StateError

    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    replica_key = None
    if args.replica_key:
        from mu_service.auth import KeyError_, ReplicaKey

        try:
            replica_key = ReplicaKey.from_file(args.replica_key)
        except KeyError_ as exc:
            console.print(f"mu-service: error: {exc}", markup=False)
            return 2

    # before the maps load (which can take long): a taken port fails now, with a hint
    for endpoint in _listen_endpoints(args):
        if port_in_use(endpoint):
            console.print(f"mu-service: error: {_port_hint(endpoint)}", markup=False)
            return 2

    try:
        specs = [resolve_map_spec(m) for m in args.map]
    except ValueError as exc:
        console.print(f"mu-service: error: {exc}")
        return 2
    names = [n for n, _ in specs]
    if len(set(names)) != len(names):
        console.print(f"mu-service: error: duplicate map names in {names}")
        return 2
    robots: dict[str, float] = {}
    for spec in args.robot:
        name, sep, value = spec.partition("=")
        try:
            radius = float(value)
        except ValueError:
            radius = float("nan")
        if not sep or not name or not (0 <= radius <= 10.0):
            print(f"mu-service: --robot expects NAME=RADIUS with 0 <= RADIUS <= 10 metres, got {spec!r}",
                  file=sys.stderr)
            return 2
        robots[name] = radius
    from mu_schemas import limits
    from mu_service.budget import mib
    from mu_service.planner import MemoryBudgetExceeded

    for name, path in specs:  # before decoding anything: the grid limits, from the file headers
        shape = _peek_shape(path)
        if shape is not None and (max(shape) > limits.MAX_GRID_SIDE or shape[0] * shape[1] > limits.MAX_GRID_CELLS):
            console.print(f"mu-service: error: map {name!r} ({path}) is {shape[0]}x{shape[1]} cells; grids may "
                          f"have at most {limits.MAX_GRID_SIDE} cells a side and {limits.MAX_GRID_CELLS} cells")
            return 2
    elapsed = warm_kernels(lambda text: console.print(text, markup=False))
    if elapsed > _COMPILE_NOTICE_S:
        console.print(f"mu-service: kernels ready in {elapsed:.1f} s", markup=False)
    try:
        options = map_settings(args.map_option, names)
        map_stale_ms = map_time_bounds(options)
    except ValueError as exc:
        console.print(f"mu-service: error: {exc}")
        return 2
    try:
        engine = Engine(cache_mb=args.cache_mb, state_dir=args.state_dir, default_deadline_ms=args.deadline_ms,
                        robots=robots, memory_mb=args.memory_mb, workers=args.workers, corners=args.corners,
                        cost_weight=args.cost_weight, set_aside_bad_state=args.set_aside_bad_state,
                        max_stale_versions=args.max_stale_versions, max_stale_ms=args.max_stale_ms,
                        refresh_cpu=args.refresh_cpu, slow_plan_ms=args.log_slow_ms,
                        background_nice=args.background_nice, ack_wait_ms=args.ack_wait_ms,
                        map_stale_ms=map_stale_ms)
    except MemoryBudgetExceeded as exc:
        console.print(f"mu-service: error: {exc}")
        return 2
    try:
        grids = {}
        t_load = {}
        for name, path in specs:
            t0 = time.perf_counter()
            grids[name] = load_map(path, options[name], args.corners, args.cost_weight)
            t_load[name] = t0
        # every map is estimated and accounted before the first one is factorized
        engine.admit([(name, g[0]) for name, g in grids.items()])
        for name, path in specs:
            t0 = t_load[name]
            grid, corners, weight = grids.pop(name)
            slot = _factorize(engine, name, grid, console, corners, weight)
            g = slot.grid
            costs = (f", costs (weight {weight:g})" if g.cost is not None else "")
            out.print(f"mu-service: map [bold]{name}[/] from {path}: {g.height}x{g.width} cells, "
                      f"{g.n_free} free, resolution {g.resolution} m, corners {corners}{costs}, version {slot.version}"
                      f"{' (resumed from ' + args.state_dir + ')' if args.state_dir and slot.version else ''}, "
                      f"ready in {time.perf_counter() - t0:.2f} s")
            if args.memory_mb is not None:
                mem = engine.budget.map_report(name) or {}
                kc = mem.get("keep_cells")
                out.print(f"mu-service: map [bold]{name}[/] holds {mib(mem.get('resident_bytes', 0))} "
                          f"(estimated {mib(mem.get('estimate_bytes') or 0)} with the factorization), "
                          + (f"update matrices kept for subtrees of {kc}+ free cells "
                             f"({mib(mem.get('kept_update_bytes', 0))})" if kc is not None
                             else "no update matrices kept (every update refactorizes the map)"))
            if stop.is_set():
                engine.close()
                return 0
    except StateError as exc:
        console.print(f"mu-service: error: {exc}.\n  The service refuses to start rather than lose the versions "
                      f"in it. Restore the file from a backup, or start with --set-aside-bad-state to rename "
                      f"it aside (kept, never deleted) and serve the map from its map file at version 0.",
                      markup=False)
        engine.close()
        return 2
    except (MapLoadError, MemoryBudgetExceeded, ValueError, OSError) as exc:
        console.print(f"mu-service: error: {exc}", markup=False)
        engine.close()
        return 2
    try:
        config = build_config(args.zenoh_config, args.listen, args.connect,
                              multicast=True if args.multicast else None)
        server = Server(engine, config, workers=args.workers, queue_size=args.queue_size,
                        replicas=not args.no_replicas, replica_key=replica_key).start()
    except Exception as exc:
        text = str(exc)
        taken = [ep for ep in _listen_endpoints(args) if port_in_use(ep)]
        if taken or "in use" in text.lower():
            text = _port_hint(taken[0] if taken else "the listen endpoint") + f"\n  (Zenoh: {exc})"
        console.print(f"mu-service: error: cannot start Zenoh: {text}", markup=False)
        engine.close()
        return 2
    try:
        listen = config.get_json("listen/endpoints")
    except Exception:
        listen = "?"
    try:
        connect = config.get_json("connect/endpoints")
    except Exception:
        connect = "[]"
    out.print(f"mu-service: zenoh {config.get_json('mode')} {server.instance} listening on {listen}, "
              f"connecting to {connect}; {args.workers} workers, cache {mib(engine.cache.capacity_bytes)}"
              + ("" if args.memory_mb is None else f", memory budget {mib(engine.budget.limit)} "
                 f"({mib(engine.budget.committed())} committed)"))
    out.print(f"mu-service: ready; serving {', '.join(names)} on mu/maps/{{map}}/(plan|validate|info|field|grid|update), "
              f"status on mu/status"
              + ("" if args.no_replicas else f"; as replica {server.instance} on mu/replicas/{server.instance}/..."
                 + (f" (replica key {replica_key.fingerprint()})" if replica_key is not None
                    else " (single instance: no --replica-key)")))
    sys.stdout.flush()
    # the kernels of map updates and the refresh, off the start's path (a first start
    # compiles them: 10-13 s measured, while the service already serves plans)
    warm_update_kernels_in_background()
    try:
        while not stop.wait(0.5):
            pass
    finally:
        out.print("mu-service: shutting down")
        server.close()
        out.print("mu-service: stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
