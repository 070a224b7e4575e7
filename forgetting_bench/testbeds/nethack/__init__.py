"""NetHack imperfect cloning (FPC\x27s NetHack setting): a testbed of the matrix runner."""
