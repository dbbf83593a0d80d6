"""Dataset card templates rendered from a build's manifest."""
