"""Loads the Cap'n Proto schema once; `log.Event` is the message type of every service."""
from pathlib import Path

import capnp

capnp.remove_import_hook()
log = capnp.load(str(Path(__file__).with_name("log.capnp")))
