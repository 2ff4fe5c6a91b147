"""IB-MVS: iterative deep multi-view stereo based on binary decisions (Sormann et al., BMVC 2021)."""

__version__ = "0.1.0"
