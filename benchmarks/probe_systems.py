"""Probe systems for `sdec-trl train --system probe_systems:NAME` (run from benchmarks/).

Each is a built-in system with one training setting changed that the library does not expose
as a flag, for a diagnostic run (benchmarks/RESULTS.md says which finding used it); the
evaluation protocol is unchanged (undiscounted returns on the system's own starts).

    cd benchmarks && sdec-trl train --system probe_systems:pendubot_gamma995 --sigma 0 ...
"""

from __future__ import annotations

from sdec_trl.systems.pendubot import make_pendubot


def _with_gamma(make, gamma: float):
    def factory(sigma: float = 0.0, **options):
        system = make(sigma=sigma, **options)
        system.gamma = float(gamma)  # the training discount only; evaluation is undiscounted
        return system

    factory.__doc__ = f"{make.__name__} with the training discount {gamma}."
    return factory


#: the pendubot trained with ``gamma = 0.995`` (issue 11, finding 33)
pendubot_gamma995 = _with_gamma(make_pendubot, 0.995)
