"""Opens efc's FITS products with astropy and checks what astropy and ds9 rely on.

Usage: check_fits.py SPEC_JSON, where SPEC_JSON is
  {"files": [...], "fiber_pixel": [x, y], "fiber_lam0_d": [x, y]}
(the fiber's 0-based pixel on the camera and its position in lambda0/D,
both computed by the caller from the configuration). For every file:
verify('exception') passes, with every astropy warning an error; CHECKSUM
and DATASUM are present and verify; BUNIT parses as a FITS unit; DATE,
DATE-OBS, EFCVERS and LAMBDA0 are present; the linear WCS parses, and on a
camera image (CTYPE1 = 'XOFFSET') maps the fiber's pixel to its position
within 1e-9 lambda0/D. Prints one line per file; exits non-zero on the
first failure.
"""

import json
import sys
import warnings

import astropy.units as u
from astropy.io import fits
from astropy.wcs import WCS


def check(path, spec):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with fits.open(path, checksum=True) as hdul:
            hdul.verify("exception")
            hdu = hdul[0]
            h = hdu.header
            for key in ["CHECKSUM", "DATASUM", "DATE", "DATE-OBS", "EFCVERS", "LAMBDA0", "BUNIT"]:
                assert key in h, f"{path}: no {key}"
            assert hdu.verify_checksum() == 1, f"{path}: CHECKSUM does not verify"
            assert hdu.verify_datasum() == 1, f"{path}: DATASUM does not verify"
            unit = u.Unit(h["BUNIT"], format="fits")
            wcs = WCS(h)
            note = ""
            if h.get("CTYPE1") == "XOFFSET":
                px, py = spec["fiber_pixel"]
                x, y = wcs.pixel_to_world_values(px, py)
                fx, fy = spec["fiber_lam0_d"]
                assert abs(x - fx) < 1e-9 and abs(y - fy) < 1e-9, (
                    f"{path}: pixel ({px}, {py}) -> ({x}, {y}), fiber at ({fx}, {fy})"
                )
                note = f", fiber pixel ({px}, {py}) -> ({float(x):.6g}, {float(y):.6g}) lambda0/D"
            print(f"{path}: ok (BUNIT {unit!r}, CTYPE {list(wcs.wcs.ctype)}{note})")


def main():
    spec = json.loads(sys.argv[1])
    assert spec["files"], "no files"
    for path in spec["files"]:
        check(path, spec)


if __name__ == "__main__":
    main()
