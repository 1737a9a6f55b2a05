"""Writes topics of a recording as FITS with efc.to_fits (tests/python_package.rs
reads them back with efc_io's reader and compares them with efc_bus's).

Usage: to_fits_topics.py RECORDING OUT_DIR TOPIC... ; writes OUT_DIR/<topic, '/' -> '_'>.fits
and prints one line per file: the topic, the data's shape and the header columns.
"""

import os
import sys

import efc


def main():
    path, out, topics = sys.argv[1], sys.argv[2], sys.argv[3:]
    rec = efc.read_recording(path)
    for topic in topics:
        file = os.path.join(out, topic.replace("/", "_") + ".fits")
        efc.to_fits(rec[topic], file, recording=rec)
        print(topic, rec[topic].stack().shape, ",".join(rec[topic].header.dtype.names))


if __name__ == "__main__":
    main()
