//! Target shapes as normal maps. (Being written.)
