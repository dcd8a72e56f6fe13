"""Scale-out on loopback: a Zenoh router (router mode), two mu-service replicas of one
map in client mode, and a balancing client.  Checks that requests spread over both
replicas, that updates reach both (same version and free-space hash), that an update
query reaching the follower is forwarded to the leader, and that SIGKILL of the leader
moves its traffic to the survivor with no failed plan, which then takes the updates."""

from __future__ import annotations

import asyncio
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

import mu_client as mc  # noqa: E402
from mu_client import PlannerClient  # noqa: E402
from mu_schemas import packb, unpackb  # noqa: E402
from mu_schemas.keys import replica_key  # noqa: E402
from mu_service.planner import GridMap  # noqa: E402

from cluster import ROOT, Replica, Router  # noqa: E402

CAVE = ROOT / "maps" / "cave.png"


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("scaleout")
    router = Router()
    replicas = [Replica(router, tmp, [str(CAVE)], "--workers", "1") for _ in range(2)]
    try:
        for r in replicas:
            r.wait_ready()
        yield router, replicas
    finally:
        for r in replicas:
            r.stop()
        router.stop()


def _infos(client, zids):
    out = {}
    for z in zids:
        data = client.query_raw(replica_key(z, "cave", "info"), timeout=5)
        out[z] = unpackb(data)
    return out


def _converged(client, zids, version, timeout=60.0):
    """Poll both replicas until they report ``version`` with one hash (or timeout).  The
    bound is generous: on a first run (a fresh checkout, as CI's) a replica's first
    update may wait for its update kernels' compilation, and convergence, not its speed,
    is what is tested (one of two fresh-clone runs at stop 26 saw version 1 still after
    10 s)."""
    deadline = time.monotonic() + timeout
    while True:
        infos = _infos(client, zids)
        states = {(i["version"], i["free_space_hash"]) for i in infos.values()}
        if states == {(version, next(iter(states))[1])} or time.monotonic() > deadline:
            return infos
        time.sleep(0.05)


def test_balance_update_and_failover(cluster):
    router, replicas = cluster
    zids = sorted(r.instance for r in replicas)
    grid = GridMap.load(ROOT / "maps" / "cave.yaml")
    free = [tuple(int(v) for v in c) for c in np.argwhere(~grid.occupied)]
    cells = [c for c in free if 5 <= c[0] < 50][:6]  # the updates' cells (4 get occupied)
    free = [c for c in free if c not in cells]
    rng = np.random.default_rng(0)

    with PlannerClient(router.endpoint, mode="client", balance=True, timeout=5.0) as client:
        assert client.replica_set is not None
        assert client.replica_set.wait("cave", 2, timeout=20) == zids
        assert [m.name for m in client.maps()] == ["cave"]  # one entry per map, not per replica

        # --- balancing: both replicas serve plans (their own status counters say so)
        before = {z: client.replica_status(z).requests.get("plan", {}).get("OK", 0) for z in zids}
        pairs = [(free[i], free[j]) for i, j in rng.integers(0, len(free), size=(60, 2)) if i != j]
        for a, b in pairs[:30]:
            client.plan("cave", a, b)
        client.plan_many([("cave", a, b) for a, b in pairs[30:]], return_exceptions=False)
        after = {z: client.replica_status(z).requests.get("plan", {}).get("OK", 0) for z in zids}
        served = {z: after[z] - before[z] for z in zids}
        assert sum(served.values()) == len(pairs), served
        assert min(served.values()) >= len(pairs) // 4, served  # both get a fair share

        # the async client balances the same way
        async def go():
            async with mc.AsyncPlannerClient(router.endpoint, mode="client", balance=True) as ac:
                assert ac.replica_set is not None
                await asyncio.to_thread(ac.replica_set.wait, "cave", 2, 20)
                plans = await ac.plan_many([("cave", a, b) for a, b in pairs], return_exceptions=False)
                assert len(plans) == len(pairs)
                return dict(ac.replica_set.sent), (await ac.replica_status(zids[0])).instance
        sent, inst = asyncio.run(go())
        assert sorted(sent) == zids and min(sent.values()) >= len(pairs) // 4, sent
        assert inst == zids[0]

        # --- updates reach both replicas, in one order; they converge
        leader, follower = zids[0], zids[1]  # smallest zid leads
        ack1 = client.update_map("cave", set_occupied=[cells[0]])  # shared key, either replica
        client.publish_update("cave", set_occupied=[cells[1]])  # a put: only the leader applies it
        # (a put is not ordered with later queries of the same client: wait for it)
        assert {i["version"] for i in _converged(client, zids, ack1.version + 1).values()} == {2}
        # an acknowledged update sent to the follower's own key: forwarded to the leader
        ack3 = unpackb(client.query_raw(replica_key(follower, "cave", "update"),
                                        packb({"set_occupied": [list(cells[2])]}), timeout=5))
        assert ack3["version"] > ack1.version
        # No wait for a negative: the put reached the follower (through the router) before
        # the leader's events that followed it, and the follower applies its queue in
        # order, so once it has applied version 3 a put it had applied too would already
        # show, as version 4 or a hash of its own.
        infos = _converged(client, zids, ack3["version"])
        states = {(i["version"], i["free_space_hash"]) for i in infos.values()}
        assert len(states) == 1, infos
        version, fsh = states.pop()
        assert version == ack3["version"] == 3, infos  # the put was applied once, not twice
        assert fsh == ack3["free_space_hash"]
        expect = grid.occupied.copy()
        for c in cells[:3]:
            expect[c] = True
        assert fsh == grid.with_grid(expect).free_space_hash()
        # plans on either replica see the update (min_version is honoured by both)
        for _ in range(4):
            assert client.plan("cave", cells[5], cells[4], min_version=3).version >= 3

        # --- SIGKILL the leader under load: no failed plan, traffic moves to the survivor
        stop = threading.Event()
        failures: list[BaseException] = []
        done = [0]

        def load() -> None:
            i = 0
            while not stop.is_set():
                a, b = pairs[i % len(pairs)]
                i += 1
                try:
                    client.plan("cave", a, b, timeout=5.0)
                    done[0] += 1
                except mc.MuError as exc:
                    failures.append(exc)

        def wait_done(n: int, timeout: float = 30.0) -> None:
            deadline = time.monotonic() + timeout
            while done[0] < n and not failures and time.monotonic() < deadline:
                time.sleep(0.02)
            assert done[0] >= n, (done[0], n, failures[:3])

        threads = [threading.Thread(target=load) for _ in range(2)]
        for t in threads:
            t.start()
        wait_done(20)  # the load runs on both replicas
        victim = next(r for r in replicas if r.instance == leader)
        at_kill = done[0]
        victim.kill()
        assert client.replica_set.wait("cave", 1, timeout=10)
        deadline = time.monotonic() + 10
        while client.replicas("cave") != [follower] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert client.replicas("cave") == [follower]
        wait_done(done[0] + 40)  # and goes on, on the survivor alone
        stop.set()
        for t in threads:
            t.join(timeout=30)
        assert done[0] > at_kill + 10, (at_kill, done[0])
        assert not failures, failures[:3]  # at most the 2 in flight could fail; the retry saves them

        # the survivor is now the leader: updates still work and it serves everything
        survivor_before = client.replica_status(follower).requests["plan"]["OK"]
        ack4 = client.update_map("cave", set_occupied=[cells[3]], timeout=10)
        assert ack4.version == version + 1
        assert client.plan("cave", cells[5], cells[4], min_version=ack4.version).version == ack4.version
        assert client.replica_status(follower).requests["plan"]["OK"] == survivor_before + 1
