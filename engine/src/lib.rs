pub use d2vla_kernels;
