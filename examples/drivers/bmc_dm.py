"""A DM driver for efc-dm on a Boston Micromachines DM (the BMC Python SDK).

UNTESTED: no BMC DM or SDK is available where efc is developed and tested.
This is documentation of how a lab fills ``efc.drivers.DmDriver``; check
every call against your SDK's manual before it drives a mirror.

Run it before ``efcctl up`` with ``[dm] backend = "driver"`` and the DM's
own limits in ``[dm]`` (``docs/DRIVERS.md``)::

    python3 examples/drivers/bmc_dm.py --serial 17DW008#094 --instance hcst --prefix efc_

Heights: efc sends metres of surface displacement about the DM's bias, one
per actuator of the n x n grid (row-major). A Multi-DM of 12 x 12 has no
corner actuators (140 driven): the corners' heights are dropped. The map
from height to the SDK's normalised command [0, 1] is the lab's calibration;
here a linear one about the bias (``--bias``, ``--nm-per-unit``), which a
MEMS DM (displacement ~ voltage squared) only approximates near its bias.
"""

import argparse

import numpy as np

import efc
from efc.drivers import DmDriver, DriverError, serve_dm


class BmcDm(DmDriver):
    def __init__(self, serial: str, n: int, bias: float, nm_per_unit: float):
        self.serial = serial
        self.n = n
        self.bias = bias
        self.nm_per_unit = nm_per_unit
        self.dm = None

    def open(self) -> None:
        import bmc  # the vendor's SDK

        self.dm = bmc.BmcDm()
        err = self.dm.open_dm(self.serial)
        if err:
            raise DriverError(10, f"open_dm({self.serial}): {self.dm.error_string(err)}")
        self.driven = self.dm.num_actuators()
        corners = {0, self.n - 1, self.n * (self.n - 1), self.n * self.n - 1}
        self.keep = [k for k in range(self.n * self.n) if self.driven == self.n * self.n or k not in corners]
        if len(self.keep) != self.driven:
            raise DriverError(11, f"{self.driven} actuators driven, the {self.n}x{self.n} grid maps {len(self.keep)}")
        self._send(np.full(self.driven, self.bias))

    def _send(self, commands: np.ndarray) -> None:
        import bmc

        if np.any(commands < 0.0) or np.any(commands > 1.0):
            raise DriverError(12, "a command outside the SDK's [0, 1]: check --bias and --nm-per-unit")
        data = bmc.DoubleVector()
        data.assign(self.driven, 0.0)
        for i, c in enumerate(commands):
            data[i] = float(c)
        err = self.dm.send_data(data)
        if err:
            raise DriverError(13, f"send_data: {self.dm.error_string(err)}")

    def write(self, heights_m: np.ndarray, applied_seq: int) -> None:
        h_nm = heights_m[self.keep] * 1e9
        self._send(self.bias + h_nm / self.nm_per_unit)

    def safe(self) -> None:
        # The DM at its bias: efc's zero height (the flat's own shape, if
        # any, is efc-dm's flat channel, written before this).
        self._send(np.full(self.driven, self.bias))

    def close(self) -> None:
        if self.dm is not None:
            self.dm.close_dm()
            self.dm = None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--serial", required=True)
    ap.add_argument("--n", type=int, default=12, help="actuators across (efc's [optics.dm] n_act)")
    ap.add_argument("--bias", type=float, default=0.5, help="normalised command of efc's zero height")
    ap.add_argument("--nm-per-unit", type=float, default=3500.0, help="surface nm per unit of command (calibration)")
    ap.add_argument("--instance", default="hcst")
    ap.add_argument("--prefix", default="efc_")
    a = ap.parse_args()
    bus = efc.Bus(instance=a.instance, prefix=a.prefix, name="efc-driver-dm")
    serve_dm(BmcDm(a.serial, a.n, a.bias, a.nm_per_unit), bus)


if __name__ == "__main__":
    main()
