//! Normal correspondence (§3.1): sectors, windows, Eq. 4 and Eq. 6. (Being written.)
