//! Robust triangle–triangle intersection and surface self-intersection tests.
//! (Being written; see issue 2.)
