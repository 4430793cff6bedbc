//! Synthetic aortic-root phantoms (being written; see the phantom issue).
