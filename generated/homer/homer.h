/* homer: every generated function, each defined in its own C file <f>.c and declared in <f>.h.
 * Include this header; compile and link the C files of the functions the program calls.
 * Written by python -m derive: do not edit. */
#ifndef HOMER_H
#define HOMER_H

#include "mass_matrix.h"
#include "constraint_matrix.h"
#include "constraint_bias.h"
#include "input_matrix.h"
#include "kinetic_gradient.h"
#include "mass_matrix_dot_qd.h"
#include "kinetic_energy.h"
#include "forward_dynamics.h"
#include "multipliers.h"
#include "inverse_dynamics.h"
#include "projected_bias.h"
#include "projected_input.h"
#include "reduced_mass.h"
#include "reduced_bias.h"
#include "reduced_input.h"
#include "pd_control.h"
#include "pid_control.h"
#include "control_conditioning.h"
#include "control_gram.h"
#include "motor_voltage.h"
#include "limit_forces.h"
#include "integrate.h"
#include "difference.h"
#include "configuration_rates.h"
#include "lie_bracket.h"
#include "parameter_domain.h"

#endif /* HOMER_H */
