# SPDX-License-Identifier: Apache-2.0
"""Open a sqwarp run in ParaView with the particles drawn as their true superquadric shapes (docs/paraview.md).

Run it with ParaView's Python, not sqwarp's venv:

    pvpython docs/paraview_superquadrics.py runs/demo                  # writes runs/demo/paraview.png
    pvpython docs/paraview_superquadrics.py runs/demo --png out.png --time 0.25

or in the ParaView GUI: View > Python Shell > Run Script, after setting ``RUN_DIR = "runs/demo"`` in the shell
(then the pipeline is left open in the GUI, with the time controls stepping through the frames).

Pipeline: PVD reader of ``vtk/particles.pvd`` -> Tensor Glyph (tensors ``glyph_tensor``, Extract Eigenvalues off,
Superquadric glyph of Size 1, not toroidal, ThetaRoundness = 2/m and PhiRoundness = 2/n from the first particle's
``roundness`` array), coloured by ``speed``; ``vtk/walls.pvd`` translucent; ``vtk/contacts.pvd`` (written with
``output.vtk_contacts = true``) as lines coloured by ``normal_force``. One glyph filter has one roundness pair,
so every particle is drawn with the first particle's exponents (a sqwarp study run has one shape).

This script is not run by the tests: ParaView is not installed where they run. The VTK classes behind it
(vtkTensorGlyph, vtkSuperquadricSource) are checked with the same settings in tests/test_vtk_shapes.py.
"""

import os
import sys

from paraview import servermanager
from paraview.simple import (
    ColorBy,
    GetActiveViewOrCreate,
    GetAnimationScene,
    Hide,
    PVDReader,
    Render,
    SaveScreenshot,
    Show,
    TensorGlyph,
)


def first_roundness(reader):
    """(ThetaRoundness, PhiRoundness) = (2/m, 2/n) of particle 0 of the reader's current frame."""
    data = servermanager.Fetch(reader)
    if hasattr(data, "GetBlock"):  # a multiblock on some ParaView versions
        data = data.GetBlock(0)
    return data.GetPointData().GetArray("roundness").GetTuple2(0)


def open_run(run_dir, time=None):
    """Build the pipeline in the active render view; returns the view."""
    vtk_dir = os.path.join(run_dir, "vtk")
    view = GetActiveViewOrCreate("RenderView")
    particles = PVDReader(registrationName="particles", FileName=os.path.join(vtk_dir, "particles.pvd"))
    theta, phi = first_roundness(particles)

    glyph = TensorGlyph(registrationName="superquadrics", Input=particles, GlyphType="Superquadric")
    glyph.Tensors = ["POINTS", "glyph_tensor"]
    glyph.Scalars = ["POINTS", "speed"]
    glyph.ExtractEigenvalues = 0  # glyph_tensor's columns are the scaled body axes
    glyph.ScaleFactor = 1.0
    glyph.GlyphType.Toroidal = 0  # ParaView's Superquadric is a torus by default
    glyph.GlyphType.Size = 1.0  # unit superquadric: the tensor's column lengths are the semi-axes
    glyph.GlyphType.ThetaRoundness = theta
    glyph.GlyphType.PhiRoundness = phi
    glyph.GlyphType.ThetaResolution = 24
    glyph.GlyphType.PhiResolution = 24
    shown = Show(glyph, view)
    ColorBy(shown, ("POINTS", "speed"))
    shown.SetScalarBarVisibility(view, True)
    Hide(particles, view)

    walls_pvd = os.path.join(vtk_dir, "walls.pvd")
    if os.path.exists(walls_pvd):
        walls = Show(PVDReader(registrationName="walls", FileName=walls_pvd), view)
        walls.Opacity = 0.25
    contacts_pvd = os.path.join(vtk_dir, "contacts.pvd")
    if os.path.exists(contacts_pvd):
        contacts = PVDReader(registrationName="contacts", FileName=contacts_pvd)
        net = Show(contacts, view)
        ColorBy(net, ("CELLS", "normal_force"))
        net.LineWidth = 2.0
        Hide(contacts, view)  # inside the glyphs: switch it on (and the glyphs off) in the Pipeline Browser

    scene = GetAnimationScene()
    scene.UpdateAnimationUsingDataTimeSteps()
    if time is not None:
        scene.AnimationTime = float(time)
    view.CameraPosition = [0.5, -3.0, 1.0]  # from -y, a little from above
    view.CameraViewUp = [0.0, 0.0, 1.0]
    view.ResetCamera()
    Render(view)
    return view


def main(argv):
    """``RUN_DIR [--png PATH] [--time T]``."""
    run_dir = argv[0]
    png = argv[argv.index("--png") + 1] if "--png" in argv else os.path.join(run_dir, "paraview.png")
    time = float(argv[argv.index("--time") + 1]) if "--time" in argv else None
    view = open_run(run_dir, time)
    SaveScreenshot(png, view, ImageResolution=[1600, 800])
    print("wrote", png)


if __name__ == "__main__":
    if "RUN_DIR" in globals():  # the GUI's Python shell
        open_run(globals()["RUN_DIR"])
    else:
        main(sys.argv[1:])
