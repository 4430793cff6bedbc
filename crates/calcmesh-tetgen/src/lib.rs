//! Safe binding to TetGen 1.5 (being written; see the meshing-core issue).
