"""A Zenoh router for the ops tests: ``python zrouter.py CONFIG``.

Opens a session from the json5 ``CONFIG`` (a router config from docker/zenoh/ with
test endpoints and paths), prints ``ready`` once it is open and listening, and runs
until its stdin closes (or it is killed).  It stands in for ``zenohd`` (the
eclipse/zenoh image), which is not installed here: zenoh-python embeds the same Rust
router, access-control interceptor and TLS/auth transport.
"""

import sys

import zenoh

if __name__ == "__main__":
    zenoh.init_log_from_env_or("error")
    session = zenoh.open(zenoh.Config.from_file(sys.argv[1]))
    print("ready", session.zid(), flush=True)
    try:
        sys.stdin.read()
    finally:
        session.close()
