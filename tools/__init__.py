"""Off-vehicle tools: replay of a real CAN log or a recording (``replay``, its signal maps
``signal_map``), the Foxglove live view (``view``), the linear closed-loop analysis
(``analyze``) and the paper's table and figures (``report``). They use the simulator
and the control core; neither the vehicle's code nor the simulator imports them."""
