"""One thin module per process: subscribe, call the library, publish. None imports another."""
