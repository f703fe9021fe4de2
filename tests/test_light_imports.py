"""The client and the wire schemas import without torch (planners and front-ends need no torch)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

_BLOCK_TORCH = textwrap.dedent(
    """
    import importlib.abc, sys

    class _NoTorch(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "torch" or name.startswith("torch."):
                raise ImportError("torch is blocked in this test")
            return None

    sys.meta_path.insert(0, _NoTorch())
    """
)


def _python(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", _BLOCK_TORCH + code],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_blocker_really_blocks_torch() -> None:
    out = _python("import torch")
    assert out.returncode != 0 and "blocked" in out.stderr


def test_client_and_schemas_import_without_torch() -> None:
    out = _python(
        "import ngm_client, ngm_schemas, ngm_frontends\n"
        "assert 'torch' not in sys.modules and 'ngm_service.core' not in sys.modules\n"
        "print('ok')"
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_service_package_init_is_light() -> None:
    out = _python("import ngm_service, ngm_service.config\nassert 'torch' not in sys.modules")
    assert out.returncode == 0, out.stderr
