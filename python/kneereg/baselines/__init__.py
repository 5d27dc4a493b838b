"""Peer methods kneereg is compared against (optional dependencies).

Submodules import their peer on import and raise :class:`ImportError` with the install
hint when it is absent; ``import kneereg`` never imports them.

* :mod:`kneereg.baselines.diffdrr` -- DiffDRR (``pip install "kneereg[dev]"``): the
  geometry conversion to DiffDRR's conventions (and the NCC + Adam registration baseline).
* :mod:`kneereg.baselines.nanodrr` -- nanodrr (``pip install "kneereg[dev]"``), DiffDRR's
  faster reimplementation: geometry, rendering, and its ``Registration`` module (NCC +
  Adam) in :mod:`kneereg.baselines.nanodrr_registration`.
"""
