"""erpo-torchrl: Evolutionary Robust Policy Optimization (ERPO) as a TorchRL algorithm.

Importing the package registers the environment families in gymnasium (``erpo/<Family>-L<k>-v0``):
at once where gymnasium is already imported, else as soon as it is (registering needs gymnasium,
and every ``gymnasium.make`` imports it first). It imports neither torch nor TorchRL until
``ERPOLoss`` or ``TabularPolicy`` is first used, nor gymnasium itself, so that ``erpo --help``
answers at once.
"""

import importlib
import importlib.abc
import importlib.util
import sys

__version__ = "0.1.0"
__all__ = ["ERPOLoss", "TabularPolicy", "__version__"]

_LAZY = {"ERPOLoss": "erpo_torchrl.objectives", "TabularPolicy": "erpo_torchrl.modules"}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    if name == "envs":  # not imported yet: gymnasium was not
        return importlib.import_module("erpo_torchrl.envs")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _register_envs() -> None:
    importlib.import_module("erpo_torchrl.envs")  # registers the environment families


class _AfterGymnasium(importlib.abc.MetaPathFinder):
    """Registers the environment families right after ``gymnasium`` is first imported."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname != "gymnasium":
            return None
        sys.meta_path.remove(self)  # once; the other finders find gymnasium itself
        spec = importlib.util.find_spec(fullname)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        exec_module = spec.loader.exec_module

        def exec_then_register(module):
            exec_module(module)
            _register_envs()

        spec.loader.exec_module = exec_then_register
        return spec


if "gymnasium" in sys.modules:
    _register_envs()
elif not any(isinstance(finder, _AfterGymnasium) for finder in sys.meta_path):
    sys.meta_path.insert(0, _AfterGymnasium())
