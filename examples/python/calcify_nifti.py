# %% [markdown]
# # A calcified heart mesh from a NIfTI, in a notebook
#
# Load a CTA with nibabel, calcify it with a heart mesh, write a CalculiX deck beside the
# mesh, and look at the result with PyVista off-screen (a PNG). Run it as a script or cell by cell (the `# %%` markers are
# Jupyter/VS Code cells):
#
#     pip install ./crates/calcmesh-py nibabel pyvista
#     python examples/python/calcify_nifti.py [IMAGE.nii.gz HEART.inp] [--out DIR]
#
# Without IMAGE and HEART it writes the built-in phantom and uses its files.

# %%
import argparse
import logging
from pathlib import Path

import nibabel as nib
import numpy as np

import calcmesh

logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
ap = argparse.ArgumentParser(description=__doc__)
ap.add_argument("image", nargs="?", help="CTA in HU (NIfTI)")
ap.add_argument("heart", nargs="?", help="heart mesh (.inp, .vtu, .vtk, .msh)")
ap.add_argument("--out", default="calcmesh-notebook", help="output folder")
args, _ = ap.parse_known_args()  # known only: a notebook kernel passes its own
out = Path(args.out)

if args.image and args.heart:
    image_path, heart_path = Path(args.image), Path(args.heart)
else:
    files = calcmesh.phantom(seed=0).write(out / "phantom")
    image_path, heart_path = out / "phantom" / "image.nii.gz", out / "phantom" / "heart.inp"
print("image:", image_path, " heart:", heart_path)

# %% [markdown]
# ## Load with nibabel and calcify
# `get_fdata()` and `affine` pass straight in; the heart can be a path or a `calcmesh.Mesh`.

# %%
img = nib.load(image_path)
heart = calcmesh.read_mesh(heart_path)
print(f"CTA {img.shape}, voxel {img.header.get_zooms()} mm; heart: {heart}")
# `deck.format` asks `write` for the CalculiX deck `calcmesh run --deck calculix` writes
result = calcmesh.calcify(img.get_fdata(dtype=np.float32), img.affine, heart=heart, config={"deck": {"format": "calculix"}})
report = result.report
print("success:", report["success"], report["failed_checks"] or "")
calc = result.mesh.cell_sets["CALCIFICATION"]
print(f"{len(calc)} calcification elements, {len(result.mesh.node_sets['CALC_CONTACT_NODES'])} shared nodes")
for t in report["timings"]:
    print(f"  {t['stage']:<22} {t['seconds']:7.3f} s")
print("written:", result.write(out))  # simulation.inp among them: `cd OUT && ccx simulation`

# %% [markdown]
# ## Look at it: PyVista off-screen
# Heart tissue translucent, calcification in white, saved as a PNG.

# %%
import pyvista as pv  # noqa: E402

pv.OFF_SCREEN = True
grid = result.mesh.to_pyvista()
is_calc = grid.cell_data["elset:CALCIFICATION"] == 1


def surface(cells):
    try:
        return cells.extract_surface(algorithm=None)  # PyVista >= 0.47
    except TypeError:
        return cells.extract_surface()


tissue = surface(grid.extract_cells(~is_calc))
calcification = surface(grid.extract_cells(is_calc))
plotter = pv.Plotter(off_screen=True, window_size=(900, 700))
plotter.add_mesh(tissue, color="salmon", opacity=0.3)
plotter.add_mesh(calcification, color="ivory", smooth_shading=True)
plotter.view_isometric()
png = out / "calcified.png"
plotter.screenshot(str(png))
print("picture:", png)
