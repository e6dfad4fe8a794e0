//! Bridge from marvin to SUMO's libsumo through an embedded Python interpreter (pyo3).
//!
//! Empty for now: the SUMO co-simulation issue fills it in. It is a separate crate so that the
//! pyo3 build (which needs a Python interpreter) stays out of the core tool's dependency tree.
