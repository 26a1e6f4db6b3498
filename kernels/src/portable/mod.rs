//! The portable family: scalar Rust, exact and slow. The reference every vector family is
//! tested against bit for bit, and the kernels on CPUs without a vector family.

/// The matrix-product epilogue: the reference applies GELU and the residual as passes after the product.
pub(crate) const MATMUL_EPILOGUE: crate::isa::Epilogue =
    crate::isa::Epilogue { gelu: false, residual: false };

mod conv;
mod linear;
