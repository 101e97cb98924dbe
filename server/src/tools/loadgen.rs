//! placeholder: the load generator (in progress)
