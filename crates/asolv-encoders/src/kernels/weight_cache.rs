//! A model's weights as a kernel prepares them (rounded to bf16 and packed, or in Winograd's
//! domain), kept between forwards: an inference model's weights never change, and preparing
//! them in every forward was 9% of a bf16 ResNet-50 batch-1 forward and about 8% of a bf16
//! ViT-B/14 batch-1 backbone (on AVX-512 BF16; more where AMX makes the products faster).
//!
//! Kept per weight buffer, not per layer, so that nothing a model does can make an entry
//! stale. An entry holds a [`Weak`] to the buffer's shared storage, which keeps its address
//! from being reused, and while a weak reference exists burn-flex cannot write the buffer in
//! place: `Arc::get_mut` refuses, and `Arc::make_mut` moves the values to a new allocation,
//! leaving the entry's storage dead. New weights (a training step's, a loaded checkpoint's) are
//! new buffers, prepared again on first use. Entries whose buffers are gone are dropped at the
//! next miss; while its model lives, an entry costs its prepared copy (half the f32 weights' size
//! in bf16).

use std::any::{Any, TypeId};
use std::sync::{Arc, Mutex, PoisonError, Weak};

use burn::tensor::Bytes;
use burn_flex::FlexTensor;

/// Which preparation of which weight values.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
struct Key {
    /// The address of the buffer's shared storage, and where in it the values lie.
    storage: usize,
    values: (usize, usize),
    kind: TypeId,
    /// The matrix's shape as the preparation reads it, and whatever else it depends on (the
    /// kernel it is packed for).
    dims: (usize, usize),
    variant: u8,
}

struct Entry {
    key: Key,
    storage: Weak<Bytes>,
    prepared: Arc<dyn Any + Send + Sync>,
}

static KEPT: Mutex<Vec<Entry>> = Mutex::new(Vec::new());

/// `prepare(values)`, `values` being those of `weight` (read as a `dims` matrix, for
/// `variant`): made on the first call for those values and kept while they live.
pub(super) fn prepared<T: Any + Send + Sync>(weight: &FlexTensor, values: &[f32], dims: (usize, usize), variant: u8, prepare: impl FnOnce(&[f32]) -> T) -> Arc<T> {
    let storage = weight.data_arc();
    let bytes = weight.bytes().as_ptr_range();
    assert!(bytes.contains(&values.as_ptr().cast()) && values.len() * 4 <= bytes.end as usize - values.as_ptr() as usize, "the values must be the weight's");
    let key = Key { storage: Arc::as_ptr(&storage) as usize, values: (values.as_ptr() as usize, values.len()), kind: TypeId::of::<T>(), dims, variant };
    let found = |kept: &[Entry]| kept.iter().find(|e| e.key == key).map(|e| e.prepared.clone().downcast::<T>().expect("keyed by its type"));
    if let Some(p) = found(&KEPT.lock().unwrap_or_else(PoisonError::into_inner)) {
        return p;
    }
    // Prepared outside the lock: the preparation runs rayon jobs, and a thread waiting for them
    // may steal a job that comes here.
    let made = Arc::new(prepare(values));
    let mut kept = KEPT.lock().unwrap_or_else(PoisonError::into_inner);
    kept.retain(|e| e.storage.strong_count() > 0);
    if let Some(p) = found(&kept) {
        return p;
    }
    kept.push(Entry { key, storage: Arc::downgrade(&storage), prepared: made.clone() });
    made
}

/// How many preparations of `weight`'s buffer are kept.
#[cfg(test)]
pub(super) fn kept_for(weight: &FlexTensor) -> usize {
    let storage = Arc::as_ptr(&weight.data_arc()) as usize;
    KEPT.lock().unwrap_or_else(PoisonError::into_inner).iter().filter(|e| e.key.storage == storage && e.storage.strong_count() > 0).count()
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Tensor, TensorData};
    use std::sync::atomic::{AtomicUsize, Ordering};

    fn flex(t: &Tensor<2>) -> FlexTensor {
        let Ok(f) = t.clone().try_into_primitive::<burn_flex::Flex>() else { panic!("a flex tensor") };
        f
    }

    #[test]
    fn preparations_are_kept_per_buffer_and_never_outlive_its_values() {
        let device = Device::flex();
        let calls = AtomicUsize::new(0);
        let sum = |t: &Tensor<2>| {
            let f = flex(t);
            prepared(&f, f.as_slice::<f32>().unwrap(), (2, 3), 0, |v| {
                calls.fetch_add(1, Ordering::Relaxed);
                v.iter().sum::<f32>()
            })
        };
        let w = Tensor::<2>::from_data(TensorData::new(vec![1.0f32; 6], [2, 3]), &device);
        assert_eq!((*sum(&w), *sum(&w.clone())), (6.0, 6.0));
        assert_eq!(calls.load(Ordering::Relaxed), 1, "a clone shares the buffer, and its preparation");
        assert_eq!(kept_for(&flex(&w)), 1);

        // The only owner of the buffer changes it: burn-flex would write in place, but the kept
        // weak reference makes it copy, so the new values are prepared anew.
        let doubled = w.mul_scalar(2.0);
        assert_eq!(*sum(&doubled), 12.0);
        assert_eq!(calls.load(Ordering::Relaxed), 2);

        // Another variant, or another type, of the same values is a preparation of its own.
        let f = flex(&doubled);
        let v = f.as_slice::<f32>().unwrap();
        assert_eq!(*prepared(&f, v, (2, 3), 1, |_| 0u8), 0);
        assert_eq!(*prepared(&f, v, (3, 2), 1, |_| 1u8), 1);
        assert_eq!(*prepared(&f, v, (2, 3), 1, |_| 2u16), 2);
        assert_eq!(*prepared(&f, &v[3..], (1, 3), 0, |v| v.iter().sum::<f32>()), 6.0, "a part of the buffer");
        assert_eq!(kept_for(&f), 5);
    }
}
