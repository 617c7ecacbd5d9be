"""A reader of map_server images as Nav2's map_server reads them (nav2_map_server,
map_io.cpp loadMapFromFile), for the tests: an 8-bit PGM and its YAML to the occupancy
values the speed filter gets."""

from __future__ import annotations

import re

import numpy as np
import yaml


def read_pgm(data: bytes) -> np.ndarray:
    """The (height, width) uint8 pixels of a binary (P5) 8-bit PGM, row 0 the top; comments
    (``#`` to the end of the line) in the header are skipped, as netpbm allows."""
    tokens: list[bytes] = []
    position = 0
    while len(tokens) < 4:
        match = re.compile(rb"\s*(#[^\n]*\n\s*)*(\S+)").match(data, position)
        assert match, "truncated PGM header"
        tokens.append(match.group(2))
        position = match.end()
    magic, width, height, maxval = tokens[0], *(int(t) for t in tokens[1:])
    assert magic == b"P5" and maxval == 255, (magic, maxval)
    position += 1  # the single whitespace after maxval
    pixels = np.frombuffer(data, dtype=np.uint8, count=width * height, offset=position)
    assert len(data) == position + width * height, "trailing bytes after the raster"
    return pixels.reshape(height, width)


def occupancy_values(pixels: np.ndarray, meta: dict) -> np.ndarray:
    """map_server's occupancy value of each pixel under a map YAML's mode, negate and
    thresholds: shade = p / 255, occ = 1 - shade (or shade when negated); scale mode: -1
    (unknown) is not reachable without alpha, 0 (free) below free_thresh, 100 above
    occupied_thresh, else rint((occ - free) / (occupied - free) * 100); trinary mode: 100,
    0 or -1."""
    shade = pixels.astype(np.float64) / 255.0
    occ = shade if int(meta.get("negate", 0)) else 1.0 - shade
    free, occupied = float(meta["free_thresh"]), float(meta["occupied_thresh"])
    mode = meta.get("mode", "trinary")
    if mode == "scale":
        with np.errstate(divide="ignore", invalid="ignore"):
            value = np.rint((occ - free) / (occupied - free) * 100.0)
        value = np.where(occ > occupied, 100, np.where(occ < free, 0, value))
    elif mode == "trinary":
        value = np.where(occ > occupied, 100, np.where(occ < free, 0, -1))
    else:  # raw
        value = pixels.astype(np.float64)
    return value.astype(np.int64)


def read_map(yaml_text: str, image: bytes) -> tuple[dict, np.ndarray]:
    """A map YAML and its image: the YAML's mapping and the values map_server loads."""
    meta = yaml.safe_load(yaml_text)
    return meta, occupancy_values(read_pgm(image), meta)
