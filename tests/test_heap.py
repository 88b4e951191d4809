"""The C heap setting (`latentbench.heap`)."""

from __future__ import annotations


def test_keep_freed_memory_takes_on_glibc_and_can_be_called_again() -> None:
    """The CLI and every run's worker call it; a second call (a worker's next run) is fine."""
    import platform

    from latentbench.heap import keep_freed_memory, release_freed_memory

    took = keep_freed_memory()
    assert keep_freed_memory() == took
    release_freed_memory()  # what the harness calls before each run
    if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
        assert took
