"""palletd: pallet pose estimation from depth for automated forklifts."""

__version__ = "0.1.0"
