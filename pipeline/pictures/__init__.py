"""Pictures people look at: CPU renders of scans, the cage, displacements, the body and baked takes, and the HTML
report that gathers them (docs/report.md).
"""
