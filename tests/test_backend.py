"""Mitsuba backend initialisation: the libLLVM finder and its message."""
import pytest

from fitting.backend import BackendError, find_libllvm, init_mitsuba, llvm_major


def test_llvm_major_parsing():
    assert llvm_major("/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1") == 19
    assert llvm_major("/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1") == 15
    assert llvm_major("/usr/lib/llvm-17/lib/libLLVM.so") == 17


def test_finder_picks_newest_suitable(tmp_path, monkeypatch):
    monkeypatch.delenv("DRJIT_LIBLLVM_PATH", raising=False)
    for name in ("libLLVM-14.so", "libLLVM-15.so.1", "libLLVM.so.19.1", "libLLVM-17.so"):
        (tmp_path / name).write_bytes(b"")
    assert find_libllvm((str(tmp_path / "libLLVM*"),)).endswith("libLLVM.so.19.1")


def test_finder_message_when_none_suitable(tmp_path, monkeypatch):
    monkeypatch.delenv("DRJIT_LIBLLVM_PATH", raising=False)
    (tmp_path / "libLLVM-14.so").write_bytes(b"")
    with pytest.raises(BackendError) as e:
        find_libllvm((str(tmp_path / "libLLVM*"),))
    msg = str(e.value)
    assert "apt-get install libllvm19" in msg and "\n" not in msg


def test_init_mitsuba_cpu_variant():
    info = init_mitsuba("auto")
    assert info.variant in ("llvm_ad_rgb", "cuda_ad_rgb")
    with pytest.raises(ValueError, match="device must be"):
        init_mitsuba("tpu")
