"""Loads the Cap'n Proto schema once; `log.Event` is the message type of every service.

`car` and `custom` are the files log.capnp imports (cereal's car structs, dualpilot's own messages).
"""
from pathlib import Path

import capnp

capnp.remove_import_hook()
_HERE = Path(__file__).parent
log = capnp.load(str(_HERE / "log.capnp"))
car = capnp.load(str(_HERE / "car.capnp"))
custom = capnp.load(str(_HERE / "custom.capnp"))
