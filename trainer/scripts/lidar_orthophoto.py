#!/usr/bin/env python3
"""An orthophoto painted from a coloured LiDAR survey: a real image for a survey that has
points with RGB but no photograph, so that its trees can be reconstructed and checked
against their own LiDAR (`treeon quality-eval --lidar`).

Each pixel takes the colour of the highest point in it (what a camera above would see);
empty pixels take the nearest painted pixel's colour up to `--fill` pixels away, and are
nodata (0) beyond. The grid is aligned to multiples of the cell size.

    lidar_orthophoto.py POINTS.laz OUT.tif [--cell 0.5] [--fill 3] [--crs EPSG:2193]

Needs laspy (with lazrs), numpy, scipy and GDAL's gdal_translate on the PATH.
"""

import argparse
import os
import subprocess
import sys
import tempfile

import laspy
import numpy as np
from scipy import ndimage


def paint(x, y, z, rgb, cell, fill):
    """The image (rows from the north, 3 × uint8) and its origin (west, north)."""
    west = np.floor(x.min() / cell) * cell
    north = np.ceil(y.max() / cell) * cell
    cols = int(np.ceil((x.max() - west) / cell)) or 1
    rows = int(np.ceil((north - y.min()) / cell)) or 1
    c = np.clip(((x - west) / cell).astype(np.int64), 0, cols - 1)
    r = np.clip(((north - y) / cell).astype(np.int64), 0, rows - 1)
    flat = r * cols + c
    # The highest point of each pixel: sort by pixel, then by height; the last one wins.
    order = np.lexsort((z, flat))
    last = np.ones(len(order), dtype=bool)
    last[:-1] = flat[order][1:] != flat[order][:-1]
    top = order[last]
    image = np.zeros((rows * cols, 3), dtype=np.uint8)
    # 0 is nodata: painted pixels are at least 1 in every band.
    image[flat[top]] = np.clip(rgb[top], 1, 255)
    painted = np.zeros(rows * cols, dtype=bool)
    painted[flat[top]] = True
    painted = painted.reshape(rows, cols)
    image = image.reshape(rows, cols, 3)
    distance, (ri, ci) = ndimage.distance_transform_edt(~painted, return_indices=True)
    filled = image[ri, ci]
    filled[distance > fill] = 0
    return filled, (west, north), painted.mean()


def colours(las):
    rgb = np.stack([np.asarray(las.red), np.asarray(las.green), np.asarray(las.blue)], axis=1)
    if rgb.max() > 255:  # 16-bit colours (the LAS convention) to 8 bits
        rgb = rgb / 256.0
    return np.round(rgb).astype(np.int64)


def write_geotiff(image, origin, cell, crs, out):
    rows, cols, _ = image.shape
    with tempfile.TemporaryDirectory() as tmp:
        raw = os.path.join(tmp, "image.raw")
        image.transpose(2, 0, 1).tofile(raw)  # band-sequential
        bands = "".join(
            f'<VRTRasterBand dataType="Byte" band="{b + 1}" subClass="VRTRawRasterBand">'
            f"<NoDataValue>0</NoDataValue><SourceFilename relativeToVRT=\"1\">image.raw"
            f"</SourceFilename><ImageOffset>{b * rows * cols}</ImageOffset>"
            f"<PixelOffset>1</PixelOffset><LineOffset>{cols}</LineOffset></VRTRasterBand>"
            for b in range(3)
        )
        vrt = os.path.join(tmp, "image.vrt")
        with open(vrt, "w") as f:
            f.write(
                f'<VRTDataset rasterXSize="{cols}" rasterYSize="{rows}">'
                f"<GeoTransform>{float(origin[0])!r}, {float(cell)!r}, 0, {float(origin[1])!r}, 0, "
                f"{-float(cell)!r}"
                f"</GeoTransform>{bands}</VRTDataset>"
            )
        subprocess.run(
            ["gdal_translate", "-q", "-of", "GTiff", "-a_srs", crs, "-co", "COMPRESS=DEFLATE",
             "-co", "PHOTOMETRIC=RGB", vrt, out],
            check=True,
        )


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("points", help="a LAS/LAZ file with RGB")
    ap.add_argument("out", help="the GeoTIFF to write")
    ap.add_argument("--cell", type=float, default=0.5, help="pixel size, CRS units")
    ap.add_argument("--fill", type=float, default=3.0,
                    help="paint empty pixels up to this many pixels from a point")
    ap.add_argument("--crs", help="the points' CRS [default: the file's]")
    a = ap.parse_args()
    if a.cell <= 0 or a.fill < 0:
        sys.exit("--cell must be positive and --fill at least 0")
    las = laspy.read(a.points)
    if not {"red", "green", "blue"} <= set(las.point_format.dimension_names):
        sys.exit(f"{a.points}: point format {las.point_format.id} has no colours")
    if len(las.points) == 0:
        sys.exit(f"{a.points}: no points")
    crs = a.crs
    if crs is None:
        parsed = las.header.parse_crs()
        if parsed is None:
            sys.exit(f"{a.points}: no CRS in the file; name it with --crs")
        crs = parsed.to_wkt()
    x, y, z = (np.asarray(las.x), np.asarray(las.y), np.asarray(las.z))
    image, origin, share = paint(x, y, z, colours(las), a.cell, a.fill)
    write_geotiff(image, origin, a.cell, crs, a.out)
    print(f"{a.out}: {image.shape[1]} × {image.shape[0]} px at {a.cell} "
          f"({100 * share:.1f} % of the pixels hold a point)")


if __name__ == "__main__":
    main()
