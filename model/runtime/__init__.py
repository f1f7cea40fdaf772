"""Process-wide runtime tuning for the CPU stages: BLAS threads (``blas``) and glibc
malloc (``malloc``). Set once per process by the drivers (the service, the in-process
registrar, the evaluation); why each setting is what it is: ``docs/decisions.md``."""
