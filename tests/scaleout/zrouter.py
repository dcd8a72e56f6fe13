"""A Zenoh router for the scale-out tests: ``python zrouter.py ENDPOINT``.

zenoh-python ships no ``zenohd``; a session opened in ``router`` mode with a listen
endpoint is the same Rust router.  Multicast scouting is off.  Prints ``ready ZID``
once listening and runs until stdin closes (or it is killed).
"""

import json
import sys

import zenoh

if __name__ == "__main__":
    zenoh.init_log_from_env_or("error")
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(sys.argv[1:]))
    session = zenoh.open(conf)
    print("ready", session.zid(), flush=True)
    try:
        sys.stdin.read()
    finally:
        session.close()
