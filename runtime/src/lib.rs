//! DynaMind Edge runtime.
