"""pydantic models of every protocol message.

Conventions:

* Every message has ``protocol`` (an int, :data:`PROTOCOL_VERSION`).  A request with
  another protocol version is rejected with ``INVALID_REQUEST``.
* Unknown fields of requests are rejected (``extra="forbid"``), so a typo is an error,
  not a silently ignored option.  Replies (:class:`Reply`: what the service sends) may
  gain fields within a protocol version, and a reader ignores the ones it does not know
  (``extra="ignore"``): a client keeps decoding the status, plans and events of a newer
  service (a fleet upgraded one process at a time).
* Cells are ``[row, col]`` pairs of integers, row 0 being the top row of the map
  image.  World points are ``[x, y]`` in metres in the map frame (ROS map_server
  convention: ``origin`` is the world pose of the bottom-left corner of the image).
* Lengths and obstacle distances in replies (``length``, ``d_min``, ``d_avg``) are in
  **cells**; multiply by ``resolution`` for metres.
"""

from __future__ import annotations

import math
import struct
from typing import Annotated, Any, Literal, Union

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StrictBool,
    StrictBytes,
    StrictInt,
    StrictStr,
    SerializerFunctionWrapHandler,
    model_serializer,
    model_validator,
)

from .errors import ErrorCode
from .limits import (
    MAX_DEADLINE_MS,
    MAX_DOWNSAMPLE,
    MAX_GOALS,
    MAX_GRID_CELLS,
    MAX_GRID_SIDE,
    MAX_ID_LENGTH,
    MAX_PATH_POSES,
    MAX_ROBOT_RADIUS_M,
    MAX_TOLERANCE_M,
    MAX_UPDATE_CELLS,
    MAX_UPDATE_RECTS,
)

__all__ = [
    "PROTOCOL_VERSION",
    "Cell",
    "Point",
    "Coord",
    "Cost",
    "CellCost",
    "CornerRule",
    "RequestId",
    "Message",
    "Reply",
    "ReplyPart",
    "PlanRequest",
    "Timings",
    "PlanReply",
    "PACKED_CELL",
    "PACKED_POINT",
    "PACKED_YAW",
    "InfoRequest",
    "MapInfo",
    "FieldRequest",
    "FieldReply",
    "GridRequest",
    "MapGrid",
    "Rect",
    "GridData",
    "MapUpdate",
    "UpdateAck",
    "MapEvent",
    "MapMemory",
    "ErrorReply",
    "ValidateRequest",
    "ValidateReply",
]

#: Version of this protocol; carried by every message.
PROTOCOL_VERSION = 1


def _finite_number(value: Any) -> Any:
    """Accept int or float (not bool, not str) that is finite."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError("expected a number")
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError("expected a finite number (no NaN or infinity)")
    if isinstance(value, int) and abs(value) > 2**63:
        raise ValueError("number out of range")
    return value


#: A finite int or float (world coordinates, or cells before the mode check).
Number = Annotated[Union[StrictInt, float], BeforeValidator(_finite_number)]
#: ``[row, col]``.
Cell = tuple[StrictInt, StrictInt]
#: ``[x, y]`` in metres.
Point = tuple[float, float]
#: A cell or a world point, depending on the request's ``coords``.
Coord = tuple[Number, Number]
#: A cost in Nav2 costmap units: 0 free, 1-252 graded, 253 inscribed and 254 lethal
#: (blocked), 255 unknown (blocked unless the map plans unknown cells as free).
Cost = Annotated[StrictInt, Field(ge=0, le=255)]
#: ``[row, col, cost]``.
CellCost = tuple[StrictInt, StrictInt, Cost]
#: The corner rules of a map (see the planner: a diagonal step between two blocked
#: cells is a squeeze, one past a blocked cell cuts a corner).
CornerRule = Literal["allow", "no-squeeze", "forbid"]
#: An opaque request id, echoed in the reply.
RequestId = Union[StrictInt, Annotated[StrictStr, Field(max_length=MAX_ID_LENGTH)]]


class Message(BaseModel):
    """Base of every message."""

    model_config = ConfigDict(extra="forbid", frozen=False)

    protocol: StrictInt = PROTOCOL_VERSION

    @model_validator(mode="after")
    def _check_protocol(self) -> "Message":
        if self.protocol != PROTOCOL_VERSION:
            raise ValueError(
                f"unsupported protocol version {self.protocol}; this side speaks {PROTOCOL_VERSION}"
            )
        return self


class Reply(Message):
    """Base of every message the service sends (replies, status, events, errors): fields
    a newer service added are ignored, not refused (see the module's conventions)."""

    model_config = ConfigDict(extra="ignore", frozen=False)


class ReplyPart(BaseModel):
    """Base of the nested parts of replies (timings, memory, status sections): their
    unknown fields are ignored as a :class:`Reply`'s are."""

    model_config = ConfigDict(extra="ignore")


def _check_coord_mode(coords: str, name: str, value: tuple[Any, Any]) -> None:
    if coords == "cell" and not all(isinstance(v, int) for v in value):
        raise ValueError(f"{name}: cells must be [row, col] integers when coords='cell'")


class _GoalsMixin(Message):
    goal: Coord | None = None
    goals: Annotated[list[Coord], Field(min_length=1, max_length=MAX_GOALS)] | None = None
    coords: Literal["cell", "world"] = "cell"
    #: Robot radius (metres): obstacles are inflated by it before planning.
    robot_radius: Annotated[float, Field(ge=0, le=MAX_ROBOT_RADIUS_M, allow_inf_nan=False)] | None = None
    #: A named robot profile of the service (its radius); exclusive with robot_radius.
    robot: Annotated[StrictStr, Field(min_length=1, max_length=64)] | None = None
    #: Goal tolerance (metres): a blocked goal is replaced by the nearest free cell
    #: reachable from the start within this distance (as NavFn's tolerance).
    tolerance: Annotated[float, Field(ge=0, le=MAX_TOLERANCE_M, allow_inf_nan=False)] | None = None
    #: Event weights: the paper's "uniform" 1/8, or "isotropic" (9-point Laplacian:
    #: 4/20 straight, 1/20 diagonal), which avoids needless diagonal moves.
    stencil: Literal["uniform", "isotropic"] = "uniform"

    @model_validator(mode="after")
    def _check_goals(self) -> "_GoalsMixin":
        if (self.goal is None) == (self.goals is None):
            raise ValueError("give exactly one of 'goal' and 'goals'")
        if self.robot is not None and self.robot_radius is not None:
            raise ValueError("give at most one of 'robot' and 'robot_radius'")
        for g in self.goal_list():
            _check_coord_mode(self.coords, "goal", g)
        return self

    def goal_list(self) -> list[tuple[Any, Any]]:
        """The goal(s) as a list, in the request's coordinates."""
        if self.goal is not None:
            return [self.goal]
        return list(self.goals or [])


class PlanRequest(_GoalsMixin):
    """A plan query, sent to ``mu/maps/{map}/plan``."""

    #: Optional; when given it must equal the map named in the key.
    map: StrictStr | None = None
    start: Coord
    id: RequestId | None = None
    #: Relative deadline: the service answers TIMEOUT if it cannot answer within this
    #: many milliseconds of receiving the query.
    deadline_ms: Annotated[float, Field(gt=0, le=MAX_DEADLINE_MS, allow_inf_nan=False)] | None = None
    #: Refuse (STALE_VERSION) when the map's newest version is older than this.
    min_version: Annotated[StrictInt, Field(ge=0)] | None = None
    #: Also return a smooth path following the gradient of log mu (``smooth_world``).
    smooth: StrictBool = False
    #: The robot's heading at the goal (radians, world frame, counter-clockwise from +x):
    #: the last pose's yaw.  Without it the last pose keeps the approach direction (as
    #: Nav2's ``use_final_approach_orientation``).
    goal_yaw: Annotated[float, Field(allow_inf_nan=False)] | None = None
    #: Climb the field of the map's newest version, waiting for it (its factorization
    #: and field solve) if needed.  By default (False) the service may answer from the
    #: field of an older version, within its staleness bounds, as long as the path is
    #: free in the newest version (``field_version`` in the reply says which field).
    #: Sent only when true, so that requests stay valid for services that predate it.
    fresh: StrictBool = False
    #: The path in packed form: ``cells``, ``world``, ``yaw`` (and ``smooth_world``,
    #: ``smooth_yaw``) of the reply as msgpack binaries of little-endian numbers (see
    #: :class:`PlanReply`) instead of arrays of arrays: about five times cheaper to
    #: decode for a long path.  Sent only when true, as ``fresh``.
    packed: StrictBool = False

    @model_validator(mode="after")
    def _check_start(self) -> "PlanRequest":
        _check_coord_mode(self.coords, "start", self.start)
        return self

    @model_serializer(mode="wrap")
    def _drop_default_flags(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        out: dict[str, Any] = handler(self)
        for flag in ("fresh", "packed"):
            if out.get(flag) is False:
                del out[flag]
        return out


class Timings(ReplyPart):
    """Where a request's time went, in milliseconds, measured by the service."""

    #: From arrival at the service to a worker picking it up.
    queued_ms: float
    #: Field solve (0 on a cache hit) plus path extraction.
    solve_ms: float
    #: From arrival to the reply being built.
    total_ms: float


#: Formats of the packed path (``PlanRequest.packed``): a cell is two little-endian
#: int32 (row, col), a world point two little-endian float64 (x, y), a yaw one float64.
PACKED_CELL = struct.Struct("<2i")
PACKED_POINT = struct.Struct("<2d")
PACKED_YAW = struct.Struct("<d")


def _packed_count(name: str, value: Any, fmt: struct.Struct) -> int | None:
    """The number of items of a packed field (None when it is not packed)."""
    if not isinstance(value, bytes):
        return None
    if len(value) % fmt.size:
        raise ValueError(f"{name}: a packed field of {len(value)} bytes is not a whole number of "
                         f"{fmt.size}-byte items")
    return len(value) // fmt.size


class PlanReply(Reply):
    """The answer to a PlanRequest.

    With the request's ``packed``, the path fields are binaries instead of arrays:
    ``cells`` n x (row, col) little-endian int32, ``world`` n x (x, y) and
    ``smooth_world`` m x (x, y) little-endian float64, ``yaw`` n and ``smooth_yaw``
    m little-endian float64 (:data:`PACKED_CELL`, :data:`PACKED_POINT`,
    :data:`PACKED_YAW`); :meth:`unpacked` gives the same reply with arrays.
    """

    map: str
    id: RequestId | None = None
    #: The map version the path is valid in: the newest applied version when the reply
    #: was built (every cell free in it, as every version acknowledged before the
    #: request was sent).
    version: int
    #: The map version whose field the path climbed (<= ``version``; equal with
    #: ``fresh``).  None from services that predate it.
    field_version: int | None = None
    #: The path, start first, goal last (packed: a binary, see the class docstring).
    cells: Union[list[Cell], StrictBytes]
    #: World points (metres) of the cell centres of ``cells``.
    world: Union[list[Point], StrictBytes]
    start: Cell
    #: The goal reached (one of the requested goals).
    goal: Cell
    n_steps: int
    length: float
    d_min: float
    d_avg: float
    resolution: float
    cache_hit: bool
    timings: Timings
    #: The robot radius (metres) the obstacles were inflated by.
    robot_radius: float = 0.0
    #: With ``smooth``: world points (metres) of the smooth path, start to goal.
    smooth_world: Union[list[Point], StrictBytes, None] = None
    #: The stencil the field was computed with.
    stencil: str = "uniform"
    #: The heading (radians, world frame, counter-clockwise from +x) of each pose of
    #: ``world``: towards the next pose; the last one the goal's yaw, if the request
    #: gave one, else the approach direction (0 for a one-pose path).
    yaw: Union[list[float], StrictBytes] = []
    #: With ``smooth``: the heading of each point of ``smooth_world``, by the same rule.
    smooth_yaw: Union[list[float], StrictBytes, None] = None

    @model_validator(mode="after")
    def _check_packed(self) -> "PlanReply":
        n = _packed_count("cells", self.cells, PACKED_CELL)
        if n is None:
            for name in ("world", "yaw", "smooth_world", "smooth_yaw"):
                if isinstance(getattr(self, name), bytes):
                    raise ValueError(f"{name} is packed but cells is not: a reply is packed in all "
                                     f"its path fields or in none")
            return self
        counts = {"world": _packed_count("world", self.world, PACKED_POINT),
                  "yaw": _packed_count("yaw", self.yaw, PACKED_YAW) if self.yaw != [] else n}
        for name, count in counts.items():
            if count is None:
                raise ValueError(f"cells is packed but {name} is not")
            if count != n:
                raise ValueError(f"packed {name} has {count} items for {n} cells")
        for name in ("smooth_world", "smooth_yaw"):
            if getattr(self, name) is not None and not isinstance(getattr(self, name), bytes):
                raise ValueError(f"cells is packed but {name} is not")
        m = _packed_count("smooth_world", self.smooth_world, PACKED_POINT)
        k = _packed_count("smooth_yaw", self.smooth_yaw, PACKED_YAW)
        if m is not None and k is not None and m != k:
            raise ValueError(f"packed smooth_yaw has {k} items for {m} smooth points")
        return self

    @property
    def is_packed(self) -> bool:
        """True when the path fields are binaries (the request's ``packed``)."""
        return isinstance(self.cells, bytes)

    def unpacked(self) -> "PlanReply":
        """This reply with every packed path field as arrays (itself when not packed)."""
        if not isinstance(self.cells, bytes):
            return self

        def points(b: Any) -> Any:
            return None if b is None else [tuple(p) for p in PACKED_POINT.iter_unpack(b)]

        def yaws(b: Any) -> Any:
            return [v for (v,) in PACKED_YAW.iter_unpack(b)] if isinstance(b, bytes) else b

        return self.model_copy(update={
            "cells": [tuple(c) for c in PACKED_CELL.iter_unpack(self.cells)],
            "world": points(self.world), "yaw": yaws(self.yaw),
            "smooth_world": points(self.smooth_world),
            "smooth_yaw": yaws(self.smooth_yaw),
        })


class ValidateRequest(Message):
    """A path-validity query, sent to ``mu/maps/{map}/validate`` (in the spirit of Nav2's
    ``IsPathValid``): is this path still free on the map's newest version?

    A pose is invalid when its cell is outside the map, blocked, within the robot radius
    of an obstacle, of cost ``>= max_cost``, or unknown while unknown cells count as
    obstacles; or when the step to it from the previous pose is impossible (a cell path
    jumping past an 8-neighbour or stepping diagonally against the map's corner rule; a
    world path crossing an invalid cell, or a cell corner against the rule).
    """

    map: StrictStr | None = None
    id: RequestId | None = None
    #: The poses: cells ``[row, col]`` or world points ``[x, y]`` (``coords``).
    path: Annotated[list[Coord], Field(min_length=1, max_length=MAX_PATH_POSES)]
    coords: Literal["cell", "world"] = "cell"
    #: The version the path was planned on (a PlanReply's ``version``): STALE_VERSION
    #: when the map is older; the reply says whether the map changed since.
    version: Annotated[StrictInt, Field(ge=0)] | None = None
    #: A cell of this cost or more is invalid (Nav2's rule and default, 254: only what
    #: blocks anyway).
    max_cost: Cost = 254
    #: True: unknown cells are obstacles; False: free (Nav2's default); None (the
    #: default): as the map plans them (blocked unless the map plans unknown as free).
    consider_unknown_as_obstacle: StrictBool | None = None
    #: Robot radius (metres): a pose within it of an obstacle (or the border) is invalid.
    robot_radius: Annotated[float, Field(ge=0, le=MAX_ROBOT_RADIUS_M, allow_inf_nan=False)] | None = None
    #: A named robot profile of the service (its radius); exclusive with robot_radius.
    robot: Annotated[StrictStr, Field(min_length=1, max_length=64)] | None = None
    deadline_ms: Annotated[float, Field(gt=0, le=MAX_DEADLINE_MS, allow_inf_nan=False)] | None = None

    @model_validator(mode="after")
    def _check_path(self) -> "ValidateRequest":
        if self.robot is not None and self.robot_radius is not None:
            raise ValueError("give at most one of 'robot' and 'robot_radius'")
        if self.coords == "cell":
            for i, p in enumerate(self.path):
                if not all(isinstance(v, int) for v in p):
                    raise ValueError(f"path[{i}]: cells must be [row, col] integers when coords='cell'")
        return self


class ValidateReply(Reply):
    """The answer to a ValidateRequest."""

    map: str
    id: RequestId | None = None
    #: The map version the path was checked on (the newest installed one).
    version: int
    valid: bool
    #: Indices of the invalid poses, ascending (empty when valid).
    invalid_indices: list[int]
    #: The highest cost met along the path (Nav2 units): the cost layer's value, 254
    #: for a cell blocked without a cost (or outside the map), 0 without a cost layer.
    max_cost: int
    #: Why the first invalid pose is invalid ("" when valid).
    reason: str = ""
    n_poses: int
    #: With ``version`` in the request: whether the map changed since that version.
    changed_since: bool | None = None
    #: The robot radius (metres) the check used.
    robot_radius: float = 0.0
    timings: Timings


class InfoRequest(Message):
    """Optional payload of a ``mu/maps/{map}/info`` query (an empty payload is fine)."""


class MapMemory(ReplyPart):
    """What the service keeps of one map within its memory budget (``--memory-mb``)."""

    #: Bytes resident for the map now: grid, factor, index arrays, kept update matrices.
    resident_bytes: int
    #: Of which kept update matrices (they make partial refactorization fast).
    kept_update_bytes: int
    #: Update matrices are kept for subtrees of at least this many free cells; None:
    #: none are kept, so every map update refactorizes the whole map.
    keep_cells: int | None
    #: The estimate made before factorizing (resident + transient while factorizing);
    #: None when the service runs without a budget.
    estimate_bytes: int | None
    #: Accounted peak while the newest factorization ran (0 when not reported).
    peak_bytes: int
    #: Footprint variants (robot radius, stencil) held now, and their bytes.
    variants: int
    variant_bytes: int


class MapInfo(Reply):
    """The answer to an info query."""

    name: str
    width: int
    height: int
    resolution: float
    #: World pose ``[x, y, yaw]`` of the bottom-left corner of the map image.
    origin: tuple[float, float, float]
    version: int
    #: Newest version whose factorization is ready (``== version`` unless refactoring).
    ready_version: int
    n_free: int
    free_space_hash: str
    source: str
    #: What the service keeps of this map within its memory budget.
    memory: MapMemory | None = None
    #: The map's corner rule: "no-squeeze" (no diagonal step between two blocked cells),
    #: "forbid" (none past a blocked cell, Moving AI's rule) or "allow" (the paper's).
    corners: CornerRule = "no-squeeze"
    #: Decay rate of the field per cell of the highest graded cost, 252 (0: costs ignored).
    cost_weight: float = 3.0
    #: SHA-256 of the shape and the cost layer; "" when the map has none.
    cost_hash: str = ""


class FieldRequest(_GoalsMixin):
    """A field query, sent to ``mu/maps/{map}/field``: the log-mu grid for a goal."""

    map: StrictStr | None = None
    id: RequestId | None = None
    #: Keep every ``downsample``-th row and column.
    downsample: Annotated[StrictInt, Field(ge=1, le=MAX_DOWNSAMPLE)] = 1
    #: ``f32``: little-endian float32 row-major values of log mu (blocked cells carry
    #: the core's value, typically -inf); ``png``: an 8-bit grayscale PNG, log mu of free
    #: cells scaled to 1..255 and blocked cells 0.
    format: Literal["f32", "png"] = "f32"
    deadline_ms: Annotated[float, Field(gt=0, le=MAX_DEADLINE_MS, allow_inf_nan=False)] | None = None


class FieldReply(Reply):
    map: str
    id: RequestId | None = None
    version: int
    goals: list[Cell]
    #: ``[height, width]`` of the returned grid (after downsampling).
    shape: tuple[int, int]
    downsample: int
    format: Literal["f32", "png"]
    data: bytes
    #: The solver's residual certificate.
    residual: float
    cache_hit: bool
    timings: Timings


class GridRequest(Message):
    """Optional payload of a ``mu/maps/{map}/grid`` query (an empty payload is fine)."""


class MapGrid(Reply):
    """The answer to a grid query: the map's occupancy grid at its newest version."""

    map: str
    version: int
    height: int
    width: int
    resolution: float
    #: World pose ``[x, y, yaw]`` of the bottom-left corner of the map image.
    origin: tuple[float, float, float]
    #: ``height * width`` occupancy bits, row-major, most significant bit first
    #: (``numpy.packbits``), 1 = blocked; ``ceil(height * width / 8)`` bytes.
    occupied: bytes
    free_space_hash: str
    #: The cost layer (Nav2 units, one byte per cell, row-major), or None without one.
    cost: bytes | None = None
    cost_hash: str = ""


class Rect(BaseModel):
    """An inclusive rectangle of cells, rows ``r0..r1`` and columns ``c0..c1``.

    It sets the cells occupied or free (``occupied``), or, with ``cost``, sets their
    cost (then ``occupied`` must not be given): a blocking cost (253, 254, and 255
    unless the map plans unknown cells as free) blocks them; a graded cost frees no
    cell (walls under it stay).
    """

    model_config = ConfigDict(extra="forbid")
    r0: StrictInt
    c0: StrictInt
    r1: StrictInt
    c1: StrictInt
    #: True: set the cells occupied; False: set them free; None (the default): occupied,
    #: unless ``cost`` is given.
    occupied: StrictBool | None = None
    #: Set this cost on the cells instead (Nav2 units).
    cost: Cost | None = None

    @model_validator(mode="after")
    def _check_order(self) -> "Rect":
        if self.r1 < self.r0 or self.c1 < self.c0:
            raise ValueError("rect corners must satisfy r0 <= r1 and c0 <= c1")
        if self.cost is not None and self.occupied is not None:
            raise ValueError("a rect sets either 'occupied' or a 'cost', not both")
        return self

    @property
    def sets_occupied(self) -> bool:
        """True when the rect sets its cells occupied (not free, not a cost)."""
        return self.cost is None and self.occupied is not False


class GridData(BaseModel):
    """A whole occupancy grid, row-major.

    ``encoding`` ``"u8"`` (default): ``height * width`` bytes, 0 = free, else occupied.
    ``"bits"``: ``ceil(height * width / 8)`` bytes of bits, most significant bit first
    (``numpy.packbits``), 1 = occupied; grids beyond the update payload limit in
    ``u8`` (16 MiB) fit this way up to MAX_GRID_CELLS.

    ``cost``, when given, replaces the cost layer too: ``height * width`` bytes, row-major,
    each a Nav2 cost (0-255); its blocking costs block their cells.
    """

    model_config = ConfigDict(extra="forbid")
    height: Annotated[StrictInt, Field(ge=1, le=MAX_GRID_SIDE)]
    width: Annotated[StrictInt, Field(ge=1, le=MAX_GRID_SIDE)]
    data: StrictBytes
    encoding: Literal["u8", "bits"] = "u8"
    cost: StrictBytes | None = None

    @model_validator(mode="after")
    def _check_size(self) -> "GridData":
        cells = self.height * self.width
        if cells > MAX_GRID_CELLS:
            raise ValueError(f"grid of {self.height}x{self.width} exceeds {MAX_GRID_CELLS} cells")
        need = cells if self.encoding == "u8" else -(-cells // 8)
        if len(self.data) != need:
            what = "height*width" if self.encoding == "u8" else "ceil(height*width/8)"
            raise ValueError(
                f"grid data has {len(self.data)} bytes, expected {what} = {need} ({self.encoding})"
            )
        if self.cost is not None and len(self.cost) != self.height * self.width:
            raise ValueError(
                f"grid cost has {len(self.cost)} bytes, expected height*width = {self.height * self.width}"
            )
        return self


class MapUpdate(Message):
    """A map change: cells, costs and/or rectangles, or a whole grid (not both).

    Sent as a query to ``mu/maps/{map}/update`` (acknowledged with UpdateAck) or
    published there (fire-and-forget).  The update is atomic: either all of it applies
    (and the version increments by one) or none of it does.  A cell both set occupied
    and set free (directly or through rectangles) is a contradiction and rejected, and
    so is a cell given two different costs, or a cost that blocks it (253, 254, 255
    unless unknown cells are free) while it is set free.  A blocking cost blocks its
    cell; a cost never frees one (painting graded costs over an area keeps its walls):
    only ``set_free`` (or a free rectangle) does, and freeing a cell whose cost blocks
    it resets that cost to 0 unless the update gives it a graded one.
    """

    map: StrictStr | None = None
    id: RequestId | None = None
    #: Compare-and-set: when given, the update applies only if the map's newest version
    #: equals it (else STALE_VERSION).
    base_version: Annotated[StrictInt, Field(ge=0)] | None = None
    set_occupied: Annotated[list[Cell], Field(max_length=MAX_UPDATE_CELLS)] = []
    set_free: Annotated[list[Cell], Field(max_length=MAX_UPDATE_CELLS)] = []
    rects: Annotated[list[Rect], Field(max_length=MAX_UPDATE_RECTS)] = []
    grid: GridData | None = None
    #: ``[row, col, cost]`` triples: set these cells' costs (Nav2 units).
    set_cost: Annotated[list[CellCost], Field(max_length=MAX_UPDATE_CELLS)] = []

    @model_validator(mode="after")
    def _check_form(self) -> "MapUpdate":
        has_cells = bool(self.set_occupied or self.set_free or self.rects or self.set_cost)
        if self.grid is not None and has_cells:
            raise ValueError("an update replaces the whole grid or changes cells, not both")
        if self.grid is None and not has_cells:
            raise ValueError("empty update: give set_occupied, set_free, set_cost, rects or grid")
        return self


class UpdateAck(Reply):
    """The answer to an acknowledged update, sent once it is applied and persisted."""

    map: str
    id: RequestId | None = None
    version: int
    previous_version: int
    #: Number of cells whose state actually changed.
    changed: int
    n_free: int
    free_space_hash: str
    #: True when the service runs with a state directory and the version is on disk.
    persisted: bool
    #: Number of cells whose cost changed.
    cost_changed: int = 0
    #: SHA-256 of the new cost layer ("" without one; see MapInfo).
    cost_hash: str = ""


class MapEvent(Reply):
    """Published on ``mu/maps/{map}/events`` for each applied version."""

    map: str
    version: int
    previous_version: int
    #: Cells that became occupied / free (each list capped at MAX_EVENT_CELLS).
    occupied: list[Cell]
    freed: list[Cell]
    #: True when the lists were capped; then ``bbox`` covers every changed cell.
    truncated: bool
    #: ``[r0, c0, r1, c1]`` (inclusive) around every changed cell (state or cost), or None
    #: if none changed.
    bbox: tuple[int, int, int, int] | None
    n_free: int
    free_space_hash: str
    #: The update's id, when it had one.
    update_id: RequestId | None = None
    #: ``[row, col, cost]`` of every cell whose cost changed (capped at MAX_EVENT_CELLS;
    #: ``truncated`` then).
    costs: list[CellCost] = []
    #: SHA-256 of the new cost layer ("" without one).
    cost_hash: str = ""


class ErrorReply(Reply):
    """Every failure, sent as a Zenoh error reply (``reply.err``) with msgpack payload."""

    code: ErrorCode
    #: The code's name, e.g. ``"NO_VALID_PATH"`` (redundant with ``code``; for humans).
    name: str = ""
    message: str
    details: dict[str, Any] = {}
    id: RequestId | None = None
    map: str | None = None
    #: The map version the failure refers to, when known.
    version: int | None = None

    @model_validator(mode="after")
    def _fill_name(self) -> "ErrorReply":
        if not self.name:
            self.name = self.code.name
        return self
