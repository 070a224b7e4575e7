"""Montezuma's Revenge state coverage (FPC's Montezuma setting, SPEC §1.4): :mod:`.env` (the
game started in Room 1 or Room 7), :mod:`.run` (the cell), :mod:`.testbed`."""
