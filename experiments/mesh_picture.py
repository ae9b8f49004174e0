"""A picture of an exported mesh (a PLY of python -m jaxnerf.mesh), drawn by matplotlib.

    python experiments/mesh_picture.py runs/demo/mesh_600.ply docs/mesh.png

Reads the binary PLY that jaxnerf.mesh writes (float x, y, z, optional uchar colours,
triangles) and draws each face in the mean colour of its vertices, seen from 30 degrees
above. Needs matplotlib (the [plots] extra).
"""

import sys

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

_PLY_TYPES = {"float": "<f4", "double": "<f8", "uchar": "u1"}


def read_ply(path: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, a structured array with x, y, z [, red, green, blue]; faces [F, 3])."""
    data = open(path, "rb").read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    num_vertices = num_faces = 0
    properties, element = [], None
    for words in (line.split() for line in data[:end].decode().splitlines()):
        if words[:2] == ["element", "vertex"]:
            num_vertices, element = int(words[2]), "vertex"
        elif words[:2] == ["element", "face"]:
            num_faces, element = int(words[2]), "face"
        elif words[0] == "property" and element == "vertex":
            properties.append((words[2], _PLY_TYPES[words[1]]))
    vertex_type = np.dtype(properties)
    vertices = np.frombuffer(data, vertex_type, num_vertices, end)
    face_type = np.dtype([("count", "u1"), ("index", "<i4", 3)])
    offset = end + num_vertices * vertex_type.itemsize
    faces = np.frombuffer(data, face_type, num_faces, offset)["index"]
    return vertices, faces


def main(ply_path: str, png_path: str) -> None:
    vertices, faces = read_ply(ply_path)
    xyz = np.stack([vertices["x"], vertices["y"], vertices["z"]], -1)
    colours = "grey"
    if "red" in vertices.dtype.names:
        rgb = np.stack([vertices["red"], vertices["green"], vertices["blue"]], -1) / 255.0
        colours = rgb[faces].mean(1)
    figure = plt.figure(figsize=(6, 6), dpi=100)
    axes = figure.add_subplot(projection="3d")
    axes.add_collection3d(Poly3DCollection(xyz[faces], facecolors=colours, edgecolor="none"))
    low, high = xyz.min(0), xyz.max(0)
    centre, half = (low + high) / 2, (high - low).max() / 2
    axes.set_xlim(centre[0] - half, centre[0] + half)
    axes.set_ylim(centre[1] - half, centre[1] + half)
    axes.set_zlim(centre[2] - half, centre[2] + half)
    axes.view_init(elev=30, azim=-60)
    axes.set_axis_off()
    plt.tight_layout()
    plt.savefig(png_path)
    print(f"{len(xyz)} vertices, {len(faces)} faces -> {png_path}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python experiments/mesh_picture.py MESH.ply OUT.png")
    main(sys.argv[1], sys.argv[2])
