"""Independent check of a PrefView Gaussian-splatting PLY with PyPI plyfile.

Usage: check_ply.py MODEL.ply EXPECTED.json

The file must be the reference 3DGS layout (graphdeco-inria save_ply): one
`vertex` element of float32 properties x y z nx ny nz f_dc_0..2 f_rest_0..8
opacity scale_0..2 rot_0..3, in that order, binary little-endian. EXPECTED
holds the vertex count and the first rows as the Rust writer meant them
(property name -> value). Prints a JSON summary; exits 1 on any mismatch.
"""

import json
import math
import sys

from plyfile import PlyData


def main(path, expected_path):
    expected = json.load(open(expected_path))
    ply = PlyData.read(path)
    errors = []
    if ply.text or ply.byte_order != "<":
        errors.append(f"not binary little-endian (text={ply.text}, byte order {ply.byte_order})")
    names = [e.name for e in ply.elements]
    if names != ["vertex"]:
        errors.append(f"elements {names}, want ['vertex']")
    v = ply["vertex"]
    want = (["x", "y", "z", "nx", "ny", "nz"] + [f"f_dc_{i}" for i in range(3)]
            + [f"f_rest_{i}" for i in range(9)] + ["opacity"]
            + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)])
    props = [p.name for p in v.properties]
    if props != want:
        errors.append(f"properties {props}, want {want}")
    kinds = sorted({p.val_dtype for p in v.properties})
    if kinds != ["f4"]:
        errors.append(f"property types {kinds}, want float32 only")
    if v.count != expected["count"]:
        errors.append(f"{v.count} vertices, want {expected['count']}")
    for i, row in enumerate(expected["rows"]):
        for name, value in row.items():
            got = float(v[name][i])
            if not math.isclose(got, value, rel_tol=1e-6, abs_tol=1e-7):
                errors.append(f"vertex {i} {name}: {got}, want {value}")
    # Activations as the reference stores them: a unit quaternion after
    # normalising, opacity a logit (sigmoid in 0..1), scales logs of metres.
    sizes = [math.exp(max(float(v[f"scale_{a}"][i]) for a in range(3))) for i in range(v.count)]
    print(json.dumps({
        "count": int(v.count),
        "properties": len(props),
        "largest_scale_m": max(sizes) if sizes else None,
        "errors": errors[:20],
    }))
    sys.exit(1 if errors else 0)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
