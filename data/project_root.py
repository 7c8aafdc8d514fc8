"""Puts the project root on sys.path, where the data package lies: a reader run as a script
(python data/blender.py SCENE_DIR) has its own folder there instead, from any working directory."""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
