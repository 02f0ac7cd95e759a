"""host_memory (ssconv_jax/common/host_memory.py): retain_host_memory and restart_with_hugepages.
The settings are process-wide, so each case runs in a fresh interpreter, which counts its page
faults (``ru_minflt``) over repeated calls of a jitted function (the median call) whose 64 MiB
output is above glibc's largest mmap threshold."""

import os
import subprocess
import sys

import pytest

from ssconv_jax.common import host_memory

pytestmark = pytest.mark.skipif(host_memory._glibc() is None, reason="needs glibc's malloc")

SCRIPT = """
import os, resource, sys, warnings
from ssconv_jax.common.host_memory import host_memory_policy, restart_with_hugepages, retain_host_memory
mode = sys.argv[1]
if mode == "before":
    print(retain_host_memory())
if mode == "restart":
    restart_with_hugepages()  # re-executes this script once
    print(os.environ.get("GLIBC_TUNABLES", "").count("glibc.malloc.hugetlb=1"))
import jax, jax.numpy as jnp
f = jax.jit(lambda x: x[:, None] * jnp.ones((1, 64), x.dtype))  # (262144, 64) float32
x = jnp.ones((262144,), jnp.float32)
f(x).block_until_ready()
if mode == "after":
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        print(retain_host_memory())
    print("warned" if any("JAX has started" in str(w.message) for w in caught) else "silent")
pages = []
for _ in range(11):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    f(x).block_until_ready()
    pages.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(host_memory_policy(), sorted(pages[2:])[4])  # the median call after two warm-ups

"""
OUTPUT_PAGES = 262144 * 64 * 4 // 4096


def run(mode, **env):
    full = {k: v for k, v in os.environ.items()
            if k not in ("GLIBC_TUNABLES", host_memory.SYSTEM_MALLOC_ENV, host_memory._RESTARTED)}
    full.update(env)
    res = subprocess.run([sys.executable, "-c", SCRIPT, mode], env=full, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return res.stdout.split()


def test_retained_memory_is_not_faulted_in_again_on_every_call():
    policy, pages = run("none")
    assert policy == "system"
    # glibc's default: the output is mmapped and unmapped on every call
    assert float(pages) > 0.9 * OUTPUT_PAGES, pages
    applied, policy, pages = run("before")
    assert applied == "True" and policy == "retained"
    assert float(pages) < 0.1 * OUTPUT_PAGES, pages


def test_opt_out_and_late_call():
    applied, policy, pages = run("before", **{host_memory.SYSTEM_MALLOC_ENV: "1"})
    assert applied == "False" and policy == "system"
    assert float(pages) > 0.9 * OUTPUT_PAGES, pages
    applied, warned, policy, _ = run("after")  # applied, but XLA's arenas stay as they were
    assert applied == "True" and warned == "warned" and policy == "retained"


@pytest.mark.skipif(not host_memory.hugepages_available(),
                    reason="needs THP mode madvise and glibc >= 2.35")
def test_restart_with_hugepages_faults_large_buffers_in_by_huge_pages():
    count, policy, pages = run("restart", GLIBC_TUNABLES="glibc.malloc.perturb=0")
    assert count == "1" and policy == "hugepages"  # restarted once, the tunables kept
    # still mapped afresh on every call, but in 2 MiB pages
    assert float(pages) < 0.1 * OUTPUT_PAGES, pages
    count, policy, pages = run("restart", **{host_memory.SYSTEM_MALLOC_ENV: "1"})
    assert count == "0" and policy == "system"
    assert float(pages) > 0.9 * OUTPUT_PAGES, pages


def test_restart_with_hugepages_leaves_a_started_process_alone(monkeypatch):
    """No restart once jax is imported (as in this test process), once the setting is there,
    or where it cannot apply."""
    import jax  # noqa: F401

    def no_exec(*args):
        raise AssertionError("restarted")

    monkeypatch.setattr(host_memory.os, "execve", no_exec)
    monkeypatch.delenv(host_memory.SYSTEM_MALLOC_ENV, raising=False)
    monkeypatch.delenv(host_memory._RESTARTED, raising=False)
    monkeypatch.setattr(host_memory, "hugepages_available", lambda: True)
    monkeypatch.setattr(host_memory, "hugepages_requested", lambda: False)
    host_memory.restart_with_hugepages()  # jax is imported
    monkeypatch.delitem(sys.modules, "jax")
    monkeypatch.setattr(host_memory, "hugepages_requested", lambda: True)
    host_memory.restart_with_hugepages()  # the setting is there already
    monkeypatch.setattr(host_memory, "hugepages_requested", lambda: False)
    monkeypatch.setattr(host_memory, "hugepages_available", lambda: False)
    host_memory.restart_with_hugepages()  # it would change nothing


def test_hugepages_available_needs_glibc_and_thp_madvise(monkeypatch):
    monkeypatch.setattr(host_memory, "thp_mode", lambda: "always")
    assert not host_memory.hugepages_available()  # large blocks get huge pages anyway
    monkeypatch.setattr(host_memory, "thp_mode", lambda: "madvise")
    monkeypatch.setattr(host_memory, "_glibc", lambda: None)
    assert not host_memory.hugepages_available()


def test_hugepages_requested_and_thp_mode(tmp_path):
    req = host_memory.hugepages_requested
    assert req("glibc.malloc.hugetlb=1") and req("glibc.malloc.arena_max=1:glibc.malloc.hugetlb=1")
    assert not req("") and not req("glibc.malloc.hugetlb=0") and not req("glibc.malloc.hugetlb=2")
    assert not req("glibc.malloc.hugetlb=1:glibc.malloc.hugetlb=0")  # the last one counts
    f = tmp_path / "enabled"
    f.write_text("always [madvise] never\n")
    assert host_memory.thp_mode(str(f)) == "madvise"
    assert host_memory.thp_mode(str(tmp_path / "missing")) is None


def test_not_glibc_changes_nothing(monkeypatch):
    monkeypatch.setattr(host_memory, "_glibc", lambda: None)
    monkeypatch.delenv(host_memory.SYSTEM_MALLOC_ENV, raising=False)
    monkeypatch.setitem(host_memory._STATE, "policy", "system")
    assert host_memory.retain_host_memory() is False
    assert host_memory.host_memory_policy() == "system"
