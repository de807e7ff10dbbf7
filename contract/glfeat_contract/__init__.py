"""The GLFeat wire contract, shared by the library, the service and the client (numpy and msgpack only).

* :mod:`glfeat_contract.options`: every extraction and match option once (name, type, default, bounds, description)
  and the named presets.
* :mod:`glfeat_contract.wire`: the versioned msgpack/JSON wire format.
"""

__version__ = "0.1.0"
