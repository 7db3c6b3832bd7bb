"""terrain-ipp's pipeline contract for Python processes: ctypes mirrors of the payloads, the
service names and codes (``contract``), and helpers to open a mission's services with the
iceoryx2 binding (``bus``, which needs the ``iceoryx2`` and ``numpy`` packages)."""

from .contract import *  # noqa: F401,F403
