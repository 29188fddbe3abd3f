/* leonard: every generated function, each defined in its own C file <f>.c and declared in <f>.h.
 * Include this header; compile and link the C files of the functions the program calls.
 * Written by python -m derive: do not edit. */
#ifndef LEONARD_H
#define LEONARD_H

#include "mass_matrix.h"
#include "constraint_matrix.h"
#include "constraint_bias.h"
#include "input_matrix.h"
#include "kinetic_gradient.h"
#include "mass_matrix_dot_qd.h"
#include "kinetic_energy.h"
#include "forward_dynamics.h"
#include "multipliers.h"
#include "forward_dynamics_motor.h"
#include "multipliers_motor.h"
#include "inverse_dynamics.h"
#include "motor_voltage.h"
#include "sensor.h"
#include "wheel_rates.h"
#include "integrate.h"
#include "difference.h"
#include "configuration_rates.h"
#include "lie_bracket.h"
#include "linear_model.h"
#include "nominal_input.h"
#include "linear_model_motor.h"
#include "nominal_input_motor.h"
#include "output_matrix.h"
#include "parameter_domain.h"
#include "constraint_force.h"

#endif /* LEONARD_H */
