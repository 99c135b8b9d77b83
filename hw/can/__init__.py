"""The CAN/serial DAQ: its wire protocol (``daq.dbc``), the ``can`` backend and the DAQ emulator."""
