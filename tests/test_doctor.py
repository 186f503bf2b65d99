import importlib.util

from mamba_policy.doctor import run_doctor


def test_doctor_passes_on_a_working_install(capsys):
    assert run_doctor() == 0
    out = capsys.readouterr().out
    assert "[ok] headless rendering" in out and "all checks passed" in out
    backends = next(line for line in out.splitlines() if "inference backends" in line)
    assert "torch" in backends and ("openvino (+ int8 weights)" in backends) == (importlib.util.find_spec("nncf") is not None)
