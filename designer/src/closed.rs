//! Closed loop for a stack and the stacks the design agent extends: the stack's planner drives
//! the world's routes with every tool it depends on computed every frame (all-on), imported from
//! the stack's own ONNX files and run with candle at batch 1 like [`crate::eval`], scored by
//! Bench2Drive's rules ([`drivingagent_world::closed`]): driving score, collisions (a long-tail
//! hazard is a layout collision), red lights, the share driven outside the route lanes (a closed
//! lane counts). Open loop cannot show a rule kept over a whole route, or a hazard avoided by
//! the manoeuvre the plan started; this can.

use std::path::Path;

use drivingagent_world::closed::run_closed_loop;
use drivingagent_world::{RouteResult, SceneSpec};

use crate::DesignError;
use crate::eval::Evaluator;
use crate::space::DesignSpace;

/// Drive every route of `routes` with the planner of the stack at `stack`. An error of any
/// frame ends the drive with that error.
pub fn drive(stack: &Path, routes: &[SceneSpec]) -> Result<Vec<RouteResult>, DesignError> {
    let space = DesignSpace::read(stack)?;
    let plan =
        space.control.first().cloned().ok_or_else(|| DesignError::Stack("the stack has no control output".into()))?;
    let eval = Evaluator::new(&space, std::slice::from_ref(&plan))?;
    let mut results = Vec::with_capacity(routes.len());
    for spec in routes {
        let mut failed: Option<DesignError> = None;
        let r = run_closed_loop(spec, &mut |f| {
            if failed.is_some() {
                return Vec::new();
            }
            match eval.run(&space, &[f]) {
                Ok(values) => match values.get(&plan) {
                    Some(p) => drivingagent_stack::waypoints(p),
                    None => {
                        failed = Some(DesignError::Stack(format!("no tool computes the control output `{plan}`")));
                        Vec::new()
                    }
                },
                Err(e) => {
                    failed = Some(e);
                    Vec::new()
                }
            }
        });
        if let Some(e) = failed {
            return Err(e);
        }
        results.push(r);
    }
    Ok(results)
}
