"""The viewer's tests need rerun-sdk (the viz extra, which `make install` installs)."""

import pytest

pytest.importorskip("rerun", reason="rerun-sdk is not installed (pip install 'mamba-policy[viz]')")
