"""The editable templates and their parsers: the skeleton (joints, axes, mirror pairs, locks), the control cage, the
joint graph and the pose vocabulary of Table 1 (``assets_templates/``, docs/skeleton-format.md, docs/cage-format.md).
"""
