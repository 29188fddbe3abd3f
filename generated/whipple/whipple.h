/* whipple: every generated function, each defined in its own C file <f>.c and declared in <f>.h.
 * Include this header; compile and link the C files of the functions the program calls.
 * Written by python -m derive: do not edit. */
#ifndef WHIPPLE_H
#define WHIPPLE_H

#include "mass_matrix.h"
#include "constraint_matrix.h"
#include "constraint_bias.h"
#include "input_matrix.h"
#include "kinetic_gradient.h"
#include "mass_matrix_dot_qd.h"
#include "kinetic_energy.h"
#include "potential_energy.h"
#include "holonomic_residual.h"
#include "forward_dynamics.h"
#include "multipliers.h"
#include "inverse_dynamics.h"
#include "generalized_gravity.h"
#include "integrate.h"
#include "difference.h"
#include "configuration_rates.h"
#include "lie_bracket.h"
#include "linear_model.h"
#include "nominal_input.h"
#include "benchmark_matrices.h"
#include "parameter_domain.h"

#endif /* WHIPPLE_H */
