"""Dataset readers and writers (4D Association layout, Shelf-layout skeleton files)."""
