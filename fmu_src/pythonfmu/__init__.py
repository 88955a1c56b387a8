"""What the two pythonfmu FMUs share.

``shim/fmi2_shim.c`` (the strict FMI 2.0 front on the call-sequence core of
``fmu_src.fmi``), ``support`` (the slaves' run-time support and the one exit
guard), ``slave_script`` (the binder pythonfmu runs) and ``build`` (the build
tail both FMUs use).
"""
