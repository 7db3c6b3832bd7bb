"""Opening a mission's services from Python with the iceoryx2 binding, and reading map snapshots
in place in shared memory.

A mission's processes live in one iceoryx2 domain: every file of it starts with ``<domain>_``
(the launcher logs ``processes started in domain <domain>``). A reader opens a service without
asking for any QoS, so it connects to the one the pipeline sized; the pipeline admits
``pipeline.spare_ports`` such extra readers per service.
"""

import ctypes
import time

import iceoryx2 as iox2
import numpy as np

from .contract import (
    CONTRACT_VERSION,
    SNAPSHOT_LAYOUT,
    STATUS,
    SnapshotHeader,
    StatusEvent,
    service_name,
)

# A peer creating a service on a loaded machine may take longer than iceoryx2's default second.
CREATION_TIMEOUT_S = 5


def node(domain, name):
    """A node of the mission in ``domain``, named ``name``."""
    config = iox2.config.default()
    config.global_cfg.prefix = iox2.FileName.new(f"{domain}_")
    config.global_cfg.creation_timeout = iox2.Duration.from_secs(CREATION_TIMEOUT_S)
    return (
        iox2.NodeBuilder.new()
        .name(iox2.NodeName.new(name))
        .config(config)
        .create(iox2.ServiceType.Ipc)
    )


# Open failures that waiting can cure: the pipeline's processes are still creating the service
# (a reader started beside the launcher comes first), or a dead peer's files are being removed.
_TRANSIENT = ("DoesNotExist", "HangsInCreation", "IsMarkedForDestruction", "ServiceInCorruptedState",
              "ExceedsMaxNumberOfNodes", "InternalFailure")


def _open(builder, retry_s):
    deadline = time.monotonic() + retry_s
    while True:
        try:
            return builder().open()
        except iox2.PublishSubscribeOpenError as e:
            if not any(t in repr(e) for t in _TRANSIENT) or time.monotonic() >= deadline:
                raise
            time.sleep(0.005)


def open_service(n, leaf, payload, header=None, retry_s=10.0):
    """The contract's service `leaf` with its payload (a mirror, or ``iox2.Slice[c_double]``)
    and user header, without QoS; waits up to ``retry_s`` for the pipeline to create it."""

    def builder():
        b = n.service_builder(iox2.ServiceName.new(service_name(leaf))).publish_subscribe(payload)
        return b if header is None else b.user_header(header)

    return _open(builder, retry_s)


def open_snapshots(n, retry_s=10.0):
    """The snapshot service: ``[f64]`` payload (mean, then covariance) under a SnapshotHeader."""
    return open_service(n, "snapshot", iox2.Slice[ctypes.c_double], SnapshotHeader, retry_s)


def open_status(n, retry_s=10.0):
    """The status stream: StatusEvent, no header. Its publishers wait for every reader to take
    each event (nothing is lost), so a reader must keep reading it."""
    return open_service(n, "status", StatusEvent, None, retry_s)


class SnapshotError(ValueError):
    """A snapshot that does not describe a map: names the field and its value."""


class Snapshot:
    """A received map snapshot, read where fusion wrote it.

    ``mean`` (rows x cols) and ``cov`` (n x n) are read-only numpy arrays over the sample's
    shared memory: nothing is copied, and they are valid only while this object is held (call
    ``release`` or drop it to give the sample back; a subscriber may hold two at once). A tiled
    map's snapshot (``header.layout`` = SNAPSHOT_LAYOUT.TILED) holds the variances instead of
    the covariance: ``cov`` is None and ``variance`` reads them.
    """

    def __init__(self, sample):
        self._sample = sample
        self.header = SnapshotHeader.from_buffer_copy(sample.user_header().contents)
        h = self.header
        if h.contract != CONTRACT_VERSION:
            raise SnapshotError(
                f"snapshot header `contract` is {h.contract}, this reader speaks {CONTRACT_VERSION}"
            )
        n = h.rows * h.cols
        if h.layout not in (SNAPSHOT_LAYOUT.DENSE, SNAPSHOT_LAYOUT.TILED):
            raise SnapshotError(f"snapshot header `layout` is {h.layout}: neither dense (0) nor tiled (1)")
        self.tiled = h.layout == SNAPSHOT_LAYOUT.TILED
        want = 2 * n if self.tiled else n + n * n
        # The sample header counts the slice's elements (the binding's Slice.len() is in bytes).
        count = sample.header.number_of_elements
        if n == 0 or count != want:
            raise SnapshotError(
                f"snapshot payload has {count} values; `rows` {h.rows} x `cols` {h.cols} "
                f"needs {want}"
            )
        payload = sample.payload()
        values = (ctypes.c_double * count).from_address(payload.as_ptr())
        flat = np.ctypeslib.as_array(values)
        flat.flags.writeable = False
        self.address = payload.as_ptr()
        self.mean = flat[:n].reshape(h.rows, h.cols)
        self._variances = flat[n:].reshape(h.rows, h.cols) if self.tiled else None
        self.cov = None if self.tiled else flat[n:].reshape(n, n)

    @property
    def variance(self):
        """The variance map (rows x cols): a strided view of the covariance's diagonal, or a
        tiled map's variances."""
        if self.tiled:
            return self._variances
        return np.diagonal(self.cov).reshape(self.header.rows, self.header.cols)

    def trace(self):
        return float(self.variance.sum()) if self.tiled else float(np.trace(self.cov))

    def release(self):
        """Gives the sample back to fusion; the arrays must not be used after this."""
        self.mean = self.cov = self._variances = None
        if self._sample is not None:
            self._sample.delete()
            self._sample = None


class SnapshotReader:
    """Subscribes to a mission's snapshots; ``receive`` returns the newest unread one or None."""

    def __init__(self, domain, name="python-reader"):
        self.node = node(domain, name)
        self.service = open_snapshots(self.node)
        self.subscriber = self.service.subscriber_builder().create()
        self.status = open_status(self.node).subscriber_builder().create()
        self.finished = False

    def receive(self):
        sample = self.subscriber.receive()
        return None if sample is None else Snapshot(sample)

    def poll_status(self):
        """Reads the status events waiting; True once the recorder said FINISHED (the mission's
        run directory is written and everyone may leave)."""
        while (sample := self.status.receive()) is not None:
            if sample.payload().contents.kind == STATUS.FINISHED:
                self.finished = True
        return self.finished

    def publishers(self):
        """Snapshot publishers alive: 0 once fusion has left (or while it restarts)."""
        return self.service.dynamic_config.number_of_publishers

    def wait(self, seconds):
        """Sleeps; False once SIGINT or SIGTERM arrived."""
        try:
            self.node.wait(iox2.Duration.from_secs_f64(seconds))
            return True
        except iox2.NodeWaitFailure:
            return False
