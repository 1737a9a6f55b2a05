//! A linearisation of the model computed ahead of the iteration that uses
//! it.
//!
//! The Jacobian of an iteration is taken at the DM command the iteration
//! starts from, which is known as soon as the controller has published the
//! previous update: the supervisor (probe plan), the estimator (probe
//! responses) and the controller (EFC solve) each compute it then, while the
//! DM applies that command and the plant computes its light, instead of on
//! the iteration's critical path after the unprobed reading. Which
//! iterations relinearise is the in-process simulation's rule
//! ([`crate::LoopKit::relinearize`]), so the numbers are the same.

/// A value (a linearisation) held across iterations, and the iteration it
/// was computed ahead for.
#[derive(Debug)]
pub struct Ahead<T> {
    value: Option<T>,
    ready_for: Option<u64>,
    computed: u64,
}

impl<T> Default for Ahead<T> {
    fn default() -> Self {
        Ahead {
            value: None,
            ready_for: None,
            computed: 0,
        }
    }
}

impl<T> Ahead<T> {
    /// Nothing held yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// The value for iteration `it`: the one computed ahead for `it`, else
    /// the held one if `rule(it, held)` keeps it, else a new one from
    /// `compute` (at the command `it` starts from).
    pub fn for_iteration<E>(
        &mut self,
        it: u64,
        rule: impl Fn(u64, bool) -> bool,
        compute: impl FnOnce() -> Result<T, E>,
    ) -> Result<&mut T, E> {
        let have = self.value.is_some();
        let keep = have && (self.ready_for == Some(it) || !rule(it, true));
        self.ready_for = None;
        let value = match self.value.take() {
            Some(v) if keep => v,
            _ => {
                self.computed += 1;
                compute()?
            }
        };
        Ok(self.value.insert(value))
    }

    /// Computes now, with `compute`, the value iteration `it` will use if
    /// `rule(it, held)` relinearises there; call it as soon as the command
    /// `it` starts from is known.
    pub fn prepare<E>(
        &mut self,
        it: u64,
        rule: impl Fn(u64, bool) -> bool,
        compute: impl FnOnce() -> Result<T, E>,
    ) -> Result<(), E> {
        if rule(it, self.value.is_some()) {
            self.value = Some(compute()?);
            self.computed += 1;
            self.ready_for = Some(it);
        }
        Ok(())
    }

    /// Holds `value` (a Jacobian from a file, say) as the one for iteration
    /// `it`, used there whatever the rule says.
    pub fn set(&mut self, value: T, it: u64) {
        self.value = Some(value);
        self.ready_for = Some(it);
    }

    /// Drops what is held: the command changed in a way no iteration
    /// planned (a restarted controller zeroed it).
    pub fn forget(&mut self) {
        self.value = None;
        self.ready_for = None;
    }

    /// The value held, if any.
    pub fn get(&self) -> Option<&T> {
        self.value.as_ref()
    }

    /// How many values were computed so far.
    pub fn computed(&self) -> u64 {
        self.computed
    }
}

#[cfg(test)]
mod tests {
    use super::Ahead;

    /// `LoopKit::relinearize` with `relinearize_every = every`.
    fn rule(every: u64) -> impl Fn(u64, bool) -> bool {
        move |it, have| !have || it.is_multiple_of(every)
    }

    /// What an iteration computes when there is no look-ahead: the
    /// command index it linearises at, for each iteration.
    fn at_use(every: u64, iterations: u64) -> Vec<u64> {
        let mut a = Ahead::new();
        (0..iterations)
            .map(|it| {
                *a.for_iteration(it, rule(every), || Ok::<_, ()>(it))
                    .unwrap()
            })
            .collect()
    }

    #[test]
    fn computing_ahead_linearises_at_the_same_commands_as_at_use() {
        // The value is "the command it was computed at": iteration `it`
        // starts from command `it`, known at the end of iteration it − 1.
        for every in [1, 2, 3, 7] {
            let mut a = Ahead::new();
            let mut got = Vec::new();
            for it in 0..12u64 {
                got.push(
                    *a.for_iteration(it, rule(every), || Ok::<_, ()>(it))
                        .unwrap(),
                );
                a.prepare(it + 1, rule(every), || Ok::<_, ()>(it + 1))
                    .unwrap();
            }
            assert_eq!(got, at_use(every, 12), "relinearize_every = {every}");
            // And no more computations than without looking ahead (plus
            // the one prepared for the 13th iteration, when it relinearises).
            let base = at_use(every, 12)
                .windows(2)
                .filter(|w| w[0] != w[1])
                .count() as u64
                + 1;
            let extra = u64::from(12u64.is_multiple_of(every));
            assert_eq!(a.computed(), base + extra, "relinearize_every = {every}");
        }
    }

    #[test]
    fn a_value_prepared_for_another_iteration_is_not_taken() {
        let mut a = Ahead::new();
        a.prepare(5, rule(1), || Ok::<_, ()>(50)).unwrap();
        // A retried iteration 4 (the supervisor restarted it) recomputes.
        assert_eq!(
            *a.for_iteration(4, rule(1), || Ok::<_, ()>(40)).unwrap(),
            40
        );
        // Forgotten: the next use computes even where the rule would keep.
        a.forget();
        assert_eq!(
            *a.for_iteration(5, rule(100), || Ok::<_, ()>(51)).unwrap(),
            51
        );
        assert_eq!(a.computed(), 3);
    }

    #[test]
    fn a_value_set_from_a_file_is_used_for_its_iteration() {
        let mut a = Ahead::new();
        a.set(7, 0);
        assert_eq!(*a.for_iteration(0, rule(1), || Ok::<_, ()>(0)).unwrap(), 7);
        // Iteration 1 relinearises (every = 1) from the model.
        assert_eq!(*a.for_iteration(1, rule(1), || Ok::<_, ()>(1)).unwrap(), 1);
        let e = a.for_iteration(2, rule(1), || Err("model failed"));
        assert_eq!(e.unwrap_err(), "model failed");
    }
}
