from mamba_policy.doctor import run_doctor


def test_doctor_passes_on_a_working_install(capsys):
    assert run_doctor() == 0
    out = capsys.readouterr().out
    assert "[ok] headless rendering" in out and "all checks passed" in out
