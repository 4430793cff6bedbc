//! Surface topology: boundary extraction, adjacency, components, orientation, manifold
//! checks, enclosed volume and normals. (Being written; see issue 2.)
