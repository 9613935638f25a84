"""uwb-ibe: the library API (``uwb_ibe.api``: docs/api.md), the CLI and the closed-loop wiring
of ``sim`` to ``onboard``. The API's names load on first use, so ``import uwb_ibe`` is cheap and
imports nothing of numpy, the simulator or the server until one is called."""
from __future__ import annotations

__all__ = ["load_scenario", "fly", "replay", "replay_offboard", "import_csv", "import_crazyflie", "local_server",
           "compare_frameworks", "analyse_observability", "plot_profiles", "single_threaded_blas"]


def __getattr__(name: str):
    if name in __all__:
        from uwb_ibe import api

        return getattr(api, name)
    raise AttributeError(f"module 'uwb_ibe' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
