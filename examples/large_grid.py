#!/usr/bin/env python3
"""Writes the large-snapshot benchmark's occupancy grid: 460 x 460 cells (uint8 .npy, non-zero blocked)
with 120 rectangular obstacles from a fixed seed, 208 672 free cells in one component once covplan
builds its waypoint graph. Standard library only.

    python3 examples/large_grid.py /tmp/big.npy
    covplan scenarios --source /tmp/big.npy --robots 50 --episodes 1 --out /tmp/big50.jsonl
"""
import random
import sys

SIDE = 460


def main(path):
    rng = random.Random(7)
    grid = bytearray(SIDE * SIDE)
    for _ in range(120):
        h, w = rng.randint(2, 8), rng.randint(2, 8)
        y, x = rng.randint(0, SIDE - h), rng.randint(0, SIDE - w)
        for yy in range(y, y + h):
            grid[yy * SIDE + x:yy * SIDE + x + w] = b"\x01" * w
    header = "{'descr': '|u1', 'fortran_order': False, 'shape': (%d, %d), }" % (SIDE, SIDE)
    header += " " * (64 - (10 + len(header) + 1) % 64) + "\n"
    with open(path, "wb") as f:
        f.write(b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header.encode() + bytes(grid))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "big.npy")
