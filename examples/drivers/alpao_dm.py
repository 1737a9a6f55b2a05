"""A DM driver for efc-dm on an ALPAO DM (the ALPAO SDK's Python module, asdk).

UNTESTED: no ALPAO DM or SDK is available where efc is developed and tested.
This is documentation of how a lab fills ``efc.drivers.DmDriver``; check
every call against your SDK's manual before it drives a mirror.

    python3 examples/drivers/alpao_dm.py --serial BAX513 --instance hcst --prefix efc_

efc sends one height [m] per actuator of its n x n grid (row-major); an
ALPAO DM's actuators fill a disc, so the grid positions it has are listed in
``--map`` (a text file of grid indices, one per line, in the SDK's actuator
order). The SDK takes normalised commands in [-1, 1]; the map from height to
command is the lab's calibration, here linear (``--nm-per-unit``).
"""

import argparse

import numpy as np

import efc
from efc.drivers import DmDriver, DriverError, serve_dm


class AlpaoDm(DmDriver):
    def __init__(self, serial: str, grid_index: np.ndarray, nm_per_unit: float):
        self.serial = serial
        self.grid_index = grid_index
        self.nm_per_unit = nm_per_unit
        self.dm = None

    def open(self) -> None:
        from asdk import DM  # the vendor's SDK

        self.dm = DM(self.serial)
        n = int(self.dm.Get("NBOfActuator"))
        if n != len(self.grid_index):
            raise DriverError(11, f"the DM has {n} actuators, --map lists {len(self.grid_index)}")

    def write(self, heights_m: np.ndarray, applied_seq: int) -> None:
        u = heights_m[self.grid_index] * 1e9 / self.nm_per_unit
        if np.any(np.abs(u) > 1.0):
            raise DriverError(12, "a command outside the SDK's [-1, 1]: check --nm-per-unit and [dm]'s stroke")
        self.dm.Send(u.tolist())

    def safe(self) -> None:
        self.dm.Reset()  # every actuator to 0: the vendor's rest state

    def close(self) -> None:
        if self.dm is not None:
            self.dm.Reset()
            self.dm = None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--serial", required=True)
    ap.add_argument("--map", required=True, help="grid index of each SDK actuator, one per line")
    ap.add_argument("--nm-per-unit", type=float, required=True, help="surface nm per unit of command (calibration)")
    ap.add_argument("--instance", default="hcst")
    ap.add_argument("--prefix", default="efc_")
    a = ap.parse_args()
    grid_index = np.loadtxt(a.map, dtype=int, ndmin=1)
    bus = efc.Bus(instance=a.instance, prefix=a.prefix, name="efc-driver-dm")
    serve_dm(AlpaoDm(a.serial, grid_index, a.nm_per_unit), bus)


if __name__ == "__main__":
    main()
