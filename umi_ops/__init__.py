"""UMI algorithms as plain typed functions (no Dagster import anywhere in this package).

MuJoCo picks its OpenGL backend when first imported; headless OSMesa is the default here
unless ``MUJOCO_GL`` says otherwise (set it before importing mujoco yourself).
"""

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")
