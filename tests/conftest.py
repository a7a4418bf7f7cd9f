import os
import random
import sys
import zlib

import numpy as np
import pytest
from hypothesis import settings

# tests/_reference.py is imported by name from the tests.
sys.path.insert(0, os.path.dirname(__file__))

# The default profile is derandomized, so a CI run is reproducible: the same examples every run.
# `HYPOTHESIS_PROFILE=explore python -m pytest` draws fresh random examples (and more of them)
# to hunt for new counterexamples.
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.register_profile("explore", max_examples=200, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


#: Ids of the ``backend`` parameter (tests/_backends.py).
_BACKEND_IDS = ("torch", "numba", "device")


def _seed_key(node: pytest.Item) -> str:
    """The node id, less the ``backend`` parameter's id: a test's torch and numba cases draw
    the same random inputs (so they are compared on the same data, and a memoized reference
    is computed once for both)."""
    callspec = getattr(node, "callspec", None)
    if callspec is None or "backend" not in callspec.params:
        return node.nodeid
    name, _, ids = node.nodeid.partition("[")
    return name + "[" + "-".join(p for p in ids.rstrip("]").split("-") if p not in _BACKEND_IDS) + "]"


@pytest.fixture(autouse=True)
def _seeded(request: pytest.FixtureRequest) -> None:
    """Every test starts from random state fixed by its own name (:func:`_seed_key`): torch's
    and Python's global generators, and a test module's ``RNG`` (a numpy Generator) when it has
    one. A test's inputs then do not depend on which tests ran before it in the same process
    (pytest-xdist shares the tests out among processes in no fixed order)."""
    import torch  # here, not at the top: pytest-xdist's controller process runs no test

    seed = zlib.crc32(_seed_key(request.node).encode())
    torch.manual_seed(seed)
    random.seed(seed)
    module = request.module
    if isinstance(getattr(module, "RNG", None), np.random.Generator):
        module.RNG = np.random.default_rng(seed)


def _compile_share(worker: str, count: int, run_id: str) -> None:
    """Under pytest-xdist, compile a share of the numba kernels in each worker, then wait for
    the other workers' shares and load them all from numba's on-disk cache.

    Compiling is most of a fresh checkout's test time (about a minute for every kernel and
    dtype); left to the tests, each worker would compile every kernel itself. The shares split
    by dtype first (even workers float32, odd ones float64), then by kernel: a process that
    compiles several kernels of one dtype compiles the helpers they share once. Each worker
    marks its share done in a folder named for the run, and waits (at most ten minutes) for all
    marks before its first test, so that no worker compiles what another one is compiling.
    """
    import tempfile
    import time

    from midas_loss.kernels.compile import KERNELS, compile_kernels
    from midas_loss.kernels.runtime import KERNEL_DTYPES

    index = int(worker.removeprefix("gw"))
    kinds = len(KERNEL_DTYPES)
    group = [i for i in range(count) if i % kinds == index % kinds]  # workers of my dtype
    dtypes = KERNEL_DTYPES if count == 1 else KERNEL_DTYPES[index % kinds :: kinds]
    compile_kernels(KERNELS[group.index(index) :: len(group)], dtypes)
    marks = os.path.join(tempfile.gettempdir(), f"midas-loss-compile-{run_id}")
    os.makedirs(marks, exist_ok=True)
    open(os.path.join(marks, worker), "w").close()
    deadline = time.monotonic() + 600
    while len(os.listdir(marks)) < count and time.monotonic() < deadline:
        time.sleep(0.2)
    compile_kernels()  # loads the other shares from the cache


def pytest_sessionstart(session: object) -> None:
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker is None:
        return  # one process: kernels compile on first use
    import torch

    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    # The workers share the cores: as many torch threads each as leaves none oversubscribed
    # (tests that depend on a thread count set it themselves).
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // count))
    from midas_loss.core.schedule import device_schedule
    from midas_loss.kernels.runtime import HAVE_NUMBA, numba_module

    # Under MIDAS_SCHEDULE=device nothing runs the compiled kernels (an explicit numba raises).
    if HAVE_NUMBA and numba_module() is not None and not device_schedule(torch.device("cpu")):
        _compile_share(worker, count, os.environ.get("PYTEST_XDIST_TESTRUNUID", "run"))


#: The test files that take longest (several seconds of subprocesses, training or property
#: tests each), longest first. pytest-xdist hands out whole files (``--dist loadfile``) in
#: collection order (``--no-loadscope-reorder``): starting with these keeps the workers busy
#: until the end instead of leaving one alone with the wheel build.
LONG_FILES = (
    "test_exact_reference.py",
    "test_examples.py",
    "test_clustering.py",
    "test_generate_overlap.py",
    "test_generate_dist.py",
    "test_toy_study.py",
    "test_wheel.py",
    "test_modes.py",
    "test_toy_net.py",
    "test_generate.py",
    "test_cli.py",
    "test_adapters_patching.py",
    "test_target_fused.py",
    "test_device_ops_target.py",
    "test_help.py",
    "test_compile.py",
    "test_openstereo_fake.py",
    "test_openstereo_fake_online.py",
    "test_device_ops_official.py",
    "test_numba_backend.py",
    "test_toy_motorcycle.py",
    "test_losses.py",
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    here = os.path.dirname(__file__)
    missing = [name for name in LONG_FILES if not os.path.isfile(os.path.join(here, name))]
    if missing:  # a renamed file would silently lose its place
        raise pytest.UsageError(f"conftest.LONG_FILES: no such test file {missing}")
    rank = {name: i for i, name in enumerate(LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONG_FILES)))  # stable


@pytest.fixture
def device_schedule(monkeypatch: pytest.MonkeyPatch):
    """``MIDAS_SCHEDULE=device`` and one torch thread for the test: the accelerator's path on
    the CPU, every operation on this thread, so that an OpCounter sees what a GPU would launch."""
    import torch

    monkeypatch.setenv("MIDAS_SCHEDULE", "device")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
