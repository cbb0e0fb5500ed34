"""posable: range scans of a person in many poses -> a posable, animatable digital double.

Implements Allen, Curless and Popovic, "Articulated Body Deformation from Range Scan Data"
(SIGGRAPH 2002) as a USD pipeline. See ``docs/`` for the user guide.
"""

__version__ = "0.1.0"
