"""Opens efc's FITS products with astropy and checks what astropy and ds9 rely on.

Usage: check_fits.py SPEC_JSON, where SPEC_JSON is
  {"files": [...], "fiber_pixel": [x, y], "fiber_lam0_d": [x, y], "cfgsha": "..."}
(the fiber's 0-based pixel on the camera and its position in lambda0/D,
both computed by the caller from the configuration; cfgsha, optional, the
run's config.sha256). For every file: verify('exception') passes, with
every astropy warning an error; in every HDU CHECKSUM and DATASUM are
present and verify, and DATE, DATE-OBS, EFCVERS and LAMBDA0 are present
(CFGSHA equal to cfgsha when given); every HDU with image data has a BUNIT
that parses as a FITS unit and a linear WCS that parses (2-D or 3-D, the
third axis a plane index), which on a camera image or cube (CTYPE1 =
'XOFFSET') maps the fiber's pixel to its position within 1e-9 lambda0/D;
every table column's TUNIT parses as a FITS unit. Prints one line per HDU;
exits non-zero on the first failure.
"""

import json
import sys
import warnings

import astropy.units as u
from astropy.io import fits
from astropy.wcs import WCS


def check_hdu(path, k, hdu, spec):
    h = hdu.header
    where = f"{path}[{k}]"
    for key in ["CHECKSUM", "DATASUM", "DATE", "DATE-OBS", "EFCVERS", "LAMBDA0"]:
        assert key in h, f"{where}: no {key}"
    if spec.get("cfgsha"):
        assert h.get("CFGSHA") == spec["cfgsha"], f"{where}: CFGSHA {h.get('CFGSHA')!r}"
    assert hdu.verify_checksum() == 1, f"{where}: CHECKSUM does not verify"
    assert hdu.verify_datasum() == 1, f"{where}: DATASUM does not verify"
    if isinstance(hdu, fits.BinTableHDU):
        units = [u.Unit(c.unit, format="fits") for c in hdu.columns if c.unit]
        print(f"{where}: ok (table {h.get('EXTNAME')}, {len(hdu.data)} rows, units {units})")
        return
    if hdu.data is None:
        print(f"{where}: ok (header only)")
        return
    assert "BUNIT" in h, f"{where}: no BUNIT"
    unit = u.Unit(h["BUNIT"], format="fits")
    wcs = WCS(h)
    assert wcs.naxis == hdu.data.ndim, f"{where}: WCS of {wcs.naxis} axes, data {hdu.data.ndim}"
    note = ""
    if h.get("CTYPE1") == "XOFFSET":
        px, py = spec["fiber_pixel"]
        world = wcs.pixel_to_world_values(*([px, py] + [0] * (wcs.naxis - 2)))
        x, y = world[0], world[1]
        fx, fy = spec["fiber_lam0_d"]
        assert abs(x - fx) < 1e-9 and abs(y - fy) < 1e-9, (
            f"{where}: pixel ({px}, {py}) -> ({x}, {y}), fiber at ({fx}, {fy})"
        )
        note = f", fiber pixel ({px}, {py}) -> ({float(x):.6g}, {float(y):.6g}) lambda0/D"
    if wcs.naxis == 3:
        last = hdu.data.shape[0] - 1
        plane = wcs.pixel_to_world_values(0, 0, last)[2]
        assert abs(plane - last) < 1e-12, f"{where}: plane {last} -> {plane}"
    print(f"{where}: ok (BUNIT {unit!r}, shape {hdu.data.shape}, CTYPE {list(wcs.wcs.ctype)}{note})")


def check(path, spec):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with fits.open(path, checksum=True) as hdul:
            hdul.verify("exception")
            for k, hdu in enumerate(hdul):
                check_hdu(path, k, hdu, spec)


def main():
    spec = json.loads(sys.argv[1])
    assert spec["files"], "no files"
    for path in spec["files"]:
        check(path, spec)


if __name__ == "__main__":
    main()
