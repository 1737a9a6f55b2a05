//! Independent computations on the machine's cores: a model's build runs
//! its independent parts (the vortex kernel's impulse responses, the
//! camera pixels' pupil-plane modes) on scoped threads, in order, with the
//! same arithmetic as one thread (so the same bits).

/// `f` of every item, in order, on up to
/// [`std::thread::available_parallelism`] scoped threads (each takes a
/// contiguous run of the items).
pub fn map<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(items.len());
    if threads <= 1 {
        return items.iter().map(f).collect();
    }
    let chunk = items.len().div_ceil(threads);
    let f = &f;
    std::thread::scope(|s| {
        let runs: Vec<_> = items
            .chunks(chunk)
            .map(|run| s.spawn(move || run.iter().map(f).collect::<Vec<R>>()))
            .collect();
        runs.into_iter()
            .flat_map(|h| match h.join() {
                Ok(v) => v,
                // A panic in `f` is the caller's: passed on as it was.
                Err(p) => std::panic::resume_unwind(p),
            })
            .collect()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_the_order_and_every_item() {
        let items: Vec<u64> = (0..103).collect();
        assert_eq!(
            map(&items, |x| x * x),
            items.iter().map(|x| x * x).collect::<Vec<_>>()
        );
        assert!(map(&[] as &[u64], |x| *x).is_empty());
        assert_eq!(map(&[7u64], |x| x + 1), vec![8]);
    }
}
