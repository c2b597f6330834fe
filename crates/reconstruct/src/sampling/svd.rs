//! Small dense SVD kernels. (Being written.)
